//! Writes a random checkpoint, as `dualpath model init` does, without building the CLI:
//! `cargo run -p dualpath-qwen3vl --release --example init_checkpoint -- tiny DIR [SEED]`
//! (used by `scripts/make_model_fixtures.py` and `scripts/bench_hf.py`).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [preset, out, rest @ ..] = args.as_slice() else {
        return Err("usage: init_checkpoint PRESET DIR [SEED]".into());
    };
    let seed = rest.first().map(|s| s.parse()).transpose()?.unwrap_or(0);
    dualpath_qwen3vl::init_checkpoint(preset.parse()?, std::path::Path::new(out), seed)?;
    Ok(())
}
