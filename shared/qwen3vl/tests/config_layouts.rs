//! `config.json` as transformers 4.57.1 and 5.27.1 write it, for the same tiny model
//! (`tests/fixtures/config/`: the shipped planner's config loaded and saved by each
//! version's `AutoConfig`): both load to the same model settings, and keys this crate does not
//! interpret are kept.

use std::path::{Path, PathBuf};

use dualpath_qwen3vl::Qwen3VLConfig;

fn fixture(version: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(format!("tests/fixtures/config/tiny-transformers-{version}.json"))
}

#[test]
fn both_layouts_load_to_the_same_model() {
    let old = Qwen3VLConfig::from_file(&fixture("4.57.1")).unwrap();
    let new = Qwen3VLConfig::from_file(&fixture("5.27.1")).unwrap();
    let (a, b) = (&old.text_config, &new.text_config);
    assert_eq!((a.rope_theta(), b.rope_theta()), (5_000_000.0, 5_000_000.0));
    assert_eq!(a.mrope_section(), vec![4, 2, 2]);
    assert_eq!(b.mrope_section(), a.mrope_section());
    assert_eq!(
        (b.vocab_size, b.hidden_size, b.num_hidden_layers, b.head_dim, b.num_key_value_heads),
        (a.vocab_size, a.hidden_size, a.num_hidden_layers, a.head_dim, a.num_key_value_heads)
    );
    assert_eq!(new.vision_config.depth, old.vision_config.depth);
    assert_eq!(new.image_token_id, old.image_token_id);
    assert_eq!(new.tied(), old.tied());
    // 5.x keys this crate does not read are kept.
    assert!(b.extra.contains_key("pad_token_id"));
    assert!(new.vision_config.extra.contains_key("rope_parameters"));
    assert_eq!(new.extra["transformers_version"], "5.27.1");
}

#[test]
fn the_rope_base_inside_rope_parameters_is_the_one_used() {
    let text = std::fs::read_to_string(fixture("5.27.1")).unwrap();
    let dir = std::env::temp_dir().join(format!("dualpath-config5-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("config.json");
    std::fs::write(&path, text.replace("\"rope_theta\": 5000000.0", "\"rope_theta\": 1000000.0")).unwrap();
    assert_eq!(Qwen3VLConfig::from_file(&path).unwrap().text_config.rope_theta(), 1_000_000.0);
    let bad = text.replace("\"rope_theta\": 10000.0", "\"rope_theta\": 20000.0");
    std::fs::write(&path, bad).unwrap();
    let e = Qwen3VLConfig::from_file(&path).unwrap_err().to_string();
    assert!(e.contains("vision_config.rope_parameters.rope_theta"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
