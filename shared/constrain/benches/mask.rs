//! The cost of constrained decoding per token, apart from the model: a replay of the
//! shipped S-CoT labels' own tokens through each constraint, timing the mask and the
//! advance of every token, over the project tokenizer (the shipped models') and, when
//! `DUALPATH_QWEN3_TOKENIZER` names it, the real Qwen3 tokenizer (151,936 entries).
//!
//! Run: `cargo bench -p dualpath-constrain --bench mask`.

use std::time::Instant;

use dualpath_constrain::Grammars;
use dualpath_qwen3vl::tokenizer::{project_tokenizer_json, Tokenizer};
use dualpath_scot::DecodePath;

fn labels() -> Vec<String> {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples/replay/labels.jsonl"))
            .unwrap();
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["scot"].as_str().map(str::to_string))
        .take(100)
        .collect()
}

fn run(name: &str, json: &serde_json::Value, tok: &Tokenizer, vocab: usize) {
    let end = tok.require("<|im_end|>").unwrap();
    let t = Instant::now();
    let g = Grammars::new(json, vocab, end).unwrap();
    println!("[{name}] vocabulary {vocab}: grammars built in {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    let texts = labels();
    let pass = |g: &Grammars, rules: bool| {
        let (mut mask_s, mut advance_s, mut tokens) = (0.0, 0.0, 0usize);
        let mut logits = vec![0f32; vocab];
        for text in &texts {
            let ids = tok.encode(text).unwrap();
            let mut c = g.start(DecodePath::Slow, rules);
            for &id in &ids {
                let t = Instant::now();
                c.mask(&mut logits).unwrap();
                mask_s += t.elapsed().as_secs_f64();
                let t = Instant::now();
                c.advance(id).unwrap();
                advance_s += t.elapsed().as_secs_f64();
                tokens += 1;
            }
        }
        (mask_s / tokens as f64 * 1e6, advance_s / tokens as f64 * 1e6, tokens)
    };
    // The first pass finds the lexer caches cold (and compiles each rule-safe shape once),
    // the second runs as a long-lived decoder does.
    for (mode, rules, state) in [
        ("grammar", false, "cold"),
        ("grammar", false, "warm"),
        ("grammar+rules", true, "cold"),
        ("grammar+rules", true, "warm"),
    ] {
        let (mask, advance, tokens) = pass(&g, rules);
        println!(
            "  {mode:<14} {state:<7} {tokens} tokens of {} answers: mask {mask:.1} us/token, advance {advance:.1} us/token",
            texts.len()
        );
    }
}

fn main() {
    let tok = Tokenizer::project();
    run("project tokenizer", &project_tokenizer_json(), &tok, 640);
    if let Some(path) = std::env::var_os("DUALPATH_QWEN3_TOKENIZER") {
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let tok = Tokenizer::from_file(std::path::Path::new(&path)).unwrap();
        run("real Qwen3 tokenizer", &json, &tok, 151_936);
    } else {
        println!("(DUALPATH_QWEN3_TOKENIZER unset: the real Qwen3 tokenizer is left out)");
    }
}
