//! The fuzz corpora (`fuzz/corpus/<target>/`) replayed as ordinary tests, through the same
//! calls as the fuzz targets (`fuzz/fuzz_targets/`): every input kept there, seeds and
//! whatever a fuzzing session found, is judged on every `cargo test` without a panic.
//!
//! The message seeds are written by `cargo test --test fuzz_corpora -- --ignored
//! write_message_seeds` (signed with the fixed key of `check_raw_message`).

use std::path::{Path, PathBuf};

use dualpath_pipeline::scene::{parse_scenes, ImagePaths, SceneLine};
use dualpath_pipeline::PipelineConfig;
use dualpath_tensorbus::*;

fn corpus(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus").join(target);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "{} holds no input", dir.display());
    files.into_iter().map(|p| (p.clone(), std::fs::read(&p).unwrap())).collect()
}

#[test]
fn message_corpus_is_judged_and_its_valid_seeds_pass() {
    let mut accepted = 0;
    for (path, bytes) in corpus("messages") {
        let n = check_raw_message(&bytes);
        let name = path.file_name().unwrap().to_string_lossy();
        if name.starts_with("valid-") {
            assert!(n >= 1, "{name} is a valid seed but nothing accepted it");
        }
        accepted += n;
    }
    assert!(accepted > 0);
}

#[test]
fn scene_corpus_is_parsed_line_by_line() {
    for (path, bytes) in corpus("scene_lines") {
        let lines = parse_scenes(&bytes, Path::new("/scenes"), ImagePaths::Confined);
        let counted = bytes.split(|&b| b == b'\n').filter(|l| !l.iter().all(u8::is_ascii_whitespace)).count();
        assert!(lines.len() <= counted, "{}: more entries than lines", path.display());
        for l in &lines {
            if let SceneLine::Frame(f) = l {
                if let Ok(input) = &f.input {
                    assert!(
                        input.image.file().is_some_and(|f| f.starts_with("/scenes")),
                        "{}: image left the folder",
                        path.display()
                    );
                }
            }
        }
    }
}

#[test]
fn config_corpus_loads_or_names_its_error() {
    for (path, bytes) in corpus("pipeline_config") {
        let Ok(text) = std::str::from_utf8(&bytes) else { continue };
        if let Err(e) = PipelineConfig::from_toml(text, Path::new("/configs")) {
            assert!(!e.to_string().is_empty(), "{}", path.display());
        }
    }
}

#[test]
fn scot_corpus_round_trips() {
    use dualpath_scot::{check_output, parse_output};
    for (path, bytes) in corpus("parse_output") {
        let Ok(text) = std::str::from_utf8(&bytes) else { continue };
        let _ = check_output(text);
        if let Ok(output) = parse_output(text) {
            let again = parse_output(&output.to_string()).expect("canonical text parses");
            assert_eq!(again, output, "{}", path.display());
        }
    }
}

/// Valid signed messages of every kind, and one corruption of each, into the corpus.
#[test]
#[ignore = "writes fuzz/corpus/messages; run by hand to refresh the seeds"]
fn write_message_seeds() {
    use std::mem::{offset_of, size_of};
    /// The bytes of `v` up to the end of its `mac` (the types have no padding before it),
    /// then zeros for the tail padding, which is never read as a value.
    fn bytes_of<T: Copy>(v: &T, mac_end: usize) -> Vec<u8> {
        let mut out = vec![0u8; size_of::<T>()];
        // SAFETY: the first `mac_end` bytes of a #[repr(C)] value without interior padding
        // are initialised field bytes; `out` has room for them.
        unsafe { std::ptr::copy_nonoverlapping((v as *const T).cast::<u8>(), out.as_mut_ptr(), mac_end) };
        out
    }
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/messages");
    let key = RunKey::from_bytes([7; KEY_LEN]);
    let (table, len, count) = layout(&[TensorSpec::new("embeds", DType::F32, &[4, 8])]).unwrap();
    let mut h = TensorHeader {
        frame_id: 3,
        tensor_count: count,
        payload_len: len as u64,
        tensors: table,
        ..TensorHeader::default()
    };
    h.sign(&key);
    let mut tensor = bytes_of(&h, offset_of!(TensorHeader, mac) + MAC_LEN);
    tensor.extend(vec![0u8; len]);
    std::fs::write(dir.join("valid-tensor"), &tensor).unwrap();
    tensor[8] ^= 1;
    std::fs::write(dir.join("corrupt-tensor-frame-id"), &tensor).unwrap();
    fn seed<T: FixedMessage>(dir: &Path, name: &str, mut m: T, key: &RunKey, mac_end: usize) {
        m.sign(key);
        let mut b = bytes_of(&m, mac_end);
        std::fs::write(dir.join(format!("valid-{name}")), &b).unwrap();
        b[mac_end - 1] ^= 0x55;
        std::fs::write(dir.join(format!("corrupt-{name}-mac")), &b).unwrap();
    }
    let end = |offset: usize| offset + MAC_LEN;
    seed(
        &dir,
        "frame-task",
        FrameTask::new(1, 1, 2, "{\"id\":\"a\"}").unwrap(),
        &key,
        end(offset_of!(FrameTask, mac)),
    );
    seed(&dir, "p-complex", PComplex::new(1, 0.5, 1, 2), &key, end(offset_of!(PComplex, mac)));
    let answer = DecoderAnswer::new(1, dualpath_scot::DecodePath::Slow, ReportStatus::Ok, "x", 1, 1, 2);
    seed(&dir, "answer", answer, &key, end(offset_of!(DecoderAnswer, mac)));
    let report = StageReport::new(1, StageId::Encoder, ReportStatus::Ok, 1, 2);
    seed(&dir, "report", report, &key, end(offset_of!(StageReport, mac)));
    let beat = Heartbeat::new(StageId::Arbiter, StageState::Ready, None, 0);
    seed(&dir, "heartbeat", beat, &key, end(offset_of!(Heartbeat, mac)));
    let control = ControlMessage::route_to(dualpath_scot::DecodePath::Fast, 4);
    seed(&dir, "control", control, &key, end(offset_of!(ControlMessage, mac)));
}
