//! End-to-end tests of `dualpath targets` (docs/dense-targets.md): the targets sit on
//! the token grid of the planner's preprocessor at the chosen budget, a rerun keeps
//! what an earlier run finished, and a frame whose maps cannot be read is left out
//! alone, named.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Output;

use dualpath_dataengine::dense::{read_index, Shard, LIGHT_NAMES};
use dualpath_dataengine::input::read_class_map;
use dualpath_qwen3vl::preprocess::TokenGrid;
use dualpath_qwen3vl::ImageProcessorConfig;
use dualpath_world::dataset::{class_map_path, WorldLine};
use dualpath_world::render::{shown_light, SemanticClass};

mod cli;
use cli::{dualpath, stderr};

fn tmp(name: &str) -> PathBuf {
    cli::fresh_dir("cli-targets", name)
}

fn datagen(dir: &Path, extra: &[&str]) {
    let d = dir.to_str().unwrap();
    let out = dualpath(&[&["datagen", "--seed", "7", "--out", d, "--no-progress"][..], extra].concat());
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
}

fn targets(data: &Path, out: &Path, extra: &[&str]) -> Output {
    let (d, o) = (data.to_str().unwrap(), out.to_str().unwrap());
    let base = ["targets", "--data", d, "--model", "models/small-planner", "--out", o, "--no-progress"];
    dualpath(&[&base[..], extra].concat())
}

/// Every shard of a targets folder, in order.
fn shards(out: &Path) -> Vec<Shard> {
    let index = read_index(out).unwrap();
    index.shards.iter().map(|s| Shard::read(&out.join(&s.file)).unwrap()).collect()
}

fn world(data: &Path) -> Vec<WorldLine> {
    let text = std::fs::read_to_string(data.join("world.jsonl")).unwrap();
    text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn the_light_lands_on_the_tokens_of_the_planners_grid_that_hold_it_at_each_budget() {
    let dir = tmp("grid");
    let data = dir.join("data");
    datagen(&data, &["--frames", "18", "--preset", "intersection"]);
    let worlds = world(&data);
    let light_field = dualpath_dataengine::dense::FIELDS.iter().position(|&f| f == "light").unwrap();
    let mut per_budget: Vec<Vec<BTreeSet<usize>>> = Vec::new();
    for (max_pixels, cols, rows) in [(65536, 11, 5), (262_144, 20, 10)] {
        let out = dir.join(format!("px{max_pixels}"));
        let run = targets(&data, &out, &["--max-pixels", &max_pixels.to_string(), "--shard-frames", "7"]);
        assert_eq!(run.status.code(), Some(0), "{}", stderr(&run));
        let index = read_index(&out).unwrap();
        assert_eq!((index.geometry.tokens.cols, index.geometry.tokens.rows), (cols, rows));
        assert_eq!((index.frames, index.shards.len()), (18, 3));
        assert_eq!(index.fields["light"], LIGHT_NAMES.map(String::from).to_vec());
        let cfg = ImageProcessorConfig { min_pixels: 16384, max_pixels, ..ImageProcessorConfig::default() };
        let grid = TokenGrid::new(640, 320, &cfg).unwrap();
        let mut holding = Vec::new();
        let all = shards(&out);
        let rows_of = all.iter().flat_map(|s| (0..s.ids.len()).map(move |i| (s, i)));
        for ((shard, i), w) in rows_of.zip(&worlds) {
            assert_eq!(shard.ids[i], w.id);
            // The tokens whose cells hold a pixel of the light, from the stored class map.
            let classes = read_class_map(&data.join(class_map_path(&w.id)), 640, 320).unwrap();
            let want: BTreeSet<usize> = classes
                .iter()
                .enumerate()
                .filter(|(_, &c)| c == SemanticClass::TrafficLight)
                .map(|(p, _)| grid.token_of(p % 640, p / 640))
                .collect();
            let lit: BTreeSet<usize> = shard
                .row(light_field, i)
                .iter()
                .enumerate()
                .filter(|(_, &l)| l != 0)
                .map(|(t, _)| t)
                .collect();
            assert_eq!(lit, want, "frame {}", w.id);
            if let Some(&t) = lit.first() {
                let state = serde_json::to_value(shown_light(&w.scene).unwrap()).unwrap();
                assert_eq!(LIGHT_NAMES[shard.row(light_field, i)[t] as usize], state.as_str().unwrap());
            }
            holding.push(lit);
        }
        per_budget.push(holding);
    }
    let seen = per_budget[0].iter().filter(|s| !s.is_empty()).count();
    assert!(seen >= 3, "the intersection preset shows a light in most frames ({seen} of 18)");
    let moved = per_budget[0].iter().zip(&per_budget[1]).filter(|(a, b)| !a.is_empty() && a != b).count();
    assert_eq!(moved, seen, "four times the pixels puts every light on other token numbers");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_rerun_keeps_finished_shards_and_a_broken_map_leaves_out_only_its_frame() {
    let dir = tmp("rerun");
    let data = dir.join("data");
    datagen(&data, &["--frames", "10", "--width", "160", "--height", "80"]);
    let out = dir.join("targets");
    let first = targets(&data, &out, &["--shard-frames", "4"]);
    assert_eq!(first.status.code(), Some(0), "{}", stderr(&first));
    assert!(stderr(&first).contains("10 frames computed, 0 kept"), "{}", stderr(&first));
    let again = targets(&data, &out, &["--shard-frames", "4"]);
    assert!(stderr(&again).contains("0 frames computed, 10 kept"), "{}", stderr(&again));

    std::fs::write(data.join(class_map_path("f000005")), b"not a png").unwrap();
    std::fs::remove_file(out.join("shard-00001.safetensors")).unwrap();
    let broken = targets(&data, &out, &["--shard-frames", "4"]);
    assert_eq!(broken.status.code(), Some(1), "{}", stderr(&broken));
    let e = stderr(&broken);
    assert!(e.contains("classes/f000005.png"), "{e}");
    assert!(e.contains("3 frames computed, 6 kept from an earlier run, 1 skipped"), "{e}");
    let ids: Vec<String> = shards(&out).into_iter().flat_map(|s| s.ids).collect();
    assert_eq!(ids.len(), 9);
    assert!(!ids.iter().any(|id| id == "f000005"));

    // Another budget into the same folder is refused, naming the index.
    let other = targets(&data, &out, &["--shard-frames", "4", "--max-pixels", "262144"]);
    assert_eq!(other.status.code(), Some(2));
    assert!(stderr(&other).contains("index.json: made for another geometry"), "{}", stderr(&other));
    std::fs::remove_dir_all(&dir).ok();
}
