//! Parity of the Rust image processor with Hugging Face's `Qwen2VLImageProcessor`
//! (Qwen3-VL settings) on committed fixtures made by `scripts/make_preprocess_fixtures.py`.

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use dualpath_qwen3vl::preprocess::{preprocess_file, ImageProcessorConfig};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/preprocess")
}

#[test]
fn matches_hugging_face_on_every_fixture() {
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("manifest.json")).unwrap()).unwrap();
    let cases = manifest.as_array().unwrap();
    assert!(cases.len() >= 5, "fixtures missing");
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let cfg = ImageProcessorConfig {
            min_pixels: case["min_pixels"].as_u64().unwrap() as usize,
            max_pixels: case["max_pixels"].as_u64().unwrap() as usize,
            ..Default::default()
        };
        let img = fixtures().join(case["image"].as_str().unwrap());
        let ours = preprocess_file(&img, &cfg).unwrap();
        let refs =
            candle_core::safetensors::load(fixtures().join(format!("{name}.safetensors")), &Device::Cpu)
                .unwrap();
        let grid: Vec<i64> = refs["image_grid_thw"].flatten_all().unwrap().to_vec1().unwrap();
        let grid: Vec<usize> = grid.iter().map(|&g| g as usize).collect();
        assert_eq!(ours.grid_thw.to_vec(), grid, "{name}: grid");
        let dim = ours.patch_dim;
        assert_eq!(dim, 1536);

        // Full rows.
        let idx: Vec<i64> = refs["row_index"].to_vec1().unwrap();
        let rows: Vec<Vec<f32>> = refs["pixel_values_rows"].to_vec2().unwrap();
        let (mut max_abs, mut sum_abs, mut count) = (0f32, 0f64, 0usize);
        for (r, want) in idx.iter().zip(&rows) {
            let got = &ours.pixel_values[*r as usize * dim..(*r as usize + 1) * dim];
            for (a, b) in got.iter().zip(want) {
                let d = (a - b).abs();
                max_abs = max_abs.max(d);
                sum_abs += d as f64;
                count += 1;
            }
        }
        let mean_abs = sum_abs / count as f64;
        assert!(max_abs <= 0.02, "{name}: max abs diff {max_abs}");
        assert!(mean_abs <= 0.002, "{name}: mean abs diff {mean_abs}");

        // Every row, through its sum and absolute sum (1536 values each, |v| <= 1).
        let t = Tensor::from_slice(&ours.pixel_values, (ours.num_patches(), dim), &Device::Cpu).unwrap();
        let sums: Vec<f64> = t.to_dtype(candle_core::DType::F64).unwrap().sum(1).unwrap().to_vec1().unwrap();
        let abs: Vec<f64> =
            t.abs().unwrap().to_dtype(candle_core::DType::F64).unwrap().sum(1).unwrap().to_vec1().unwrap();
        let want_sums: Vec<f64> = refs["row_sum"].to_vec1().unwrap();
        let want_abs: Vec<f64> = refs["row_abs_sum"].to_vec1().unwrap();
        assert_eq!(sums.len(), want_sums.len(), "{name}: rows");
        for (i, (((s, ws), a), wa)) in sums.iter().zip(&want_sums).zip(&abs).zip(&want_abs).enumerate() {
            // Mean abs diff 0.002 over a row bounds its sum diff by 1536 * 0.002.
            assert!((s - ws).abs() <= dim as f64 * 0.002, "{name}: row {i} sum {s} vs {ws}");
            assert!((a - wa).abs() <= dim as f64 * 0.002, "{name}: row {i} abs sum {a} vs {wa}");
        }
        eprintln!("{name}: grid {grid:?}, max abs {max_abs:.2e}, mean abs {mean_abs:.2e}");
    }
}

#[test]
fn jpeg_decodes_and_zero_sized_png_is_named() {
    let dir = std::env::temp_dir().join(format!("qwen3vl-pp-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let jpg = dir.join("frame.jpg");
    let img = image::RgbImage::from_fn(120, 90, |x, y| image::Rgb([x as u8, y as u8, 128]));
    img.save(&jpg).unwrap();
    let out = preprocess_file(&jpg, &ImageProcessorConfig::default()).unwrap();
    // 90 x 120 is below 65536 pixels: scaled up to 224 x 320.
    assert_eq!(out.grid_thw, [1, 14, 20]);

    // A PNG header declaring width 0 (valid signature and IHDR layout).
    let mut png = Vec::new();
    image::RgbImage::new(4, 4)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    png[16..20].copy_from_slice(&0u32.to_be_bytes());
    let zero = dir.join("zero.png");
    std::fs::write(&zero, &png).unwrap();
    let err = preprocess_file(&zero, &ImageProcessorConfig::default()).unwrap_err();
    assert!(matches!(err, dualpath_qwen3vl::Error::ZeroSized { .. }), "{err}");
    assert!(err.to_string().contains("zero.png"));
    let missing = preprocess_file(&dir.join("nope.png"), &ImageProcessorConfig::default()).unwrap_err();
    assert!(missing.to_string().contains("nope.png"));
    let _ = std::fs::remove_dir_all(&dir);
}
