//! The preprocess stage's work on one image, part by part: decoding the file, the bicubic
//! resize, and the whole processor on the decoded pixels (resize, rescale, normalise,
//! patches), `--runs` timed rounds each (default 200) after a warm-up. Prints the median and
//! the fastest of each.
//!
//! Run: `cargo run --release -p dualpath-qwen3vl --example preprocess_speed --
//! --image examples/replay/images/f000000.png [--max-pixels 65536]`.

use std::path::Path;
use std::time::Instant;

use dualpath_qwen3vl::preprocess::{
    decode_rgb8, preprocess_rgb8, resize_bicubic_rgb8, ImageProcessorConfig, TokenGrid,
};

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned()).unwrap_or(default.into())
}

/// Median and fastest of `runs` timings of `f`, in ms, after one untimed call.
fn time(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let mut ms: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    (ms[ms.len() / 2], ms[0])
}

fn main() {
    let image = arg("--image", "examples/replay/images/f000000.png");
    let runs: usize = arg("--runs", "200").parse().expect("a run count");
    let cfg = ImageProcessorConfig {
        max_pixels: arg("--max-pixels", "65536").parse().expect("a pixel count"),
        ..ImageProcessorConfig::default()
    };
    let bytes = std::fs::read(&image).unwrap_or_else(|e| panic!("{image}: {e}"));
    let path = Path::new(&image);
    let img = decode_rgb8(&bytes, path, cfg.max_input_pixels).unwrap();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let grid = TokenGrid::new(w, h, &cfg).unwrap();
    let (rw, rh) = (grid.resized_width, grid.resized_height);
    let rgb = img.into_raw();

    let decode = time(runs, || {
        std::hint::black_box(decode_rgb8(&bytes, path, cfg.max_input_pixels).unwrap());
    });
    let resize = time(runs, || {
        std::hint::black_box(resize_bicubic_rgb8(&rgb, w, h, rw, rh));
    });
    let processor = time(runs, || {
        std::hint::black_box(preprocess_rgb8(&rgb, w, h, &cfg).unwrap());
    });
    println!("{image}: {w} x {h} -> {rw} x {rh}, median / fastest of {runs} runs (ms)");
    for (part, (median, fastest)) in [("decode", decode), ("resize", resize), ("processor", processor)] {
        println!("  {part:<10} {median:7.3} / {fastest:7.3}");
    }
}
