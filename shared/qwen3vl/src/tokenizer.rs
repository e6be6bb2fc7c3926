//! `tokenizer.json` through the `tokenizers` crate, and the project's own small tokenizer.
//!
//! The project tokenizer is a Unigram model with byte fallback, so any text encodes:
//! whole S-CoT words (with and without a leading `▁`) score best, single ASCII
//! characters next, and anything else falls back to `<0xNN>` byte tokens. The Qwen chat
//! special tokens are added tokens, matched verbatim in the input text.

use std::path::Path;

use crate::Error;

/// Qwen chat special tokens, in the order the project tokenizer gives them ids.
pub const SPECIAL_TOKENS: [&str; 9] = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
    "<|box_start|>",
    "<|box_end|>",
];

/// Words of the S-CoT contract (scot.md) and of the prompt templates.
const WORDS: &[&str] = &[
    // keys
    "environment",
    "critical_objects",
    "lanes",
    "intention",
    "reasoning",
    "action",
    "weather",
    "lighting",
    "visibility",
    "signal",
    "zone",
    "left",
    "current",
    "right",
    "route",
    "lateral",
    "longitudinal",
    "region",
    "distance",
    "motion",
    "certainty",
    // values
    "clear",
    "rain",
    "snow",
    "fog",
    "uncertain",
    "day",
    "dusk",
    "night",
    "good",
    "reduced",
    "poor",
    "none",
    "green",
    "yellow",
    "red",
    "stop_sign",
    "intersection",
    "construction",
    "crosswalk",
    "merge",
    "available",
    "conditional",
    "blocked",
    "free",
    "occupied",
    "keep",
    "straight",
    "accelerate",
    "decelerate",
    "stop",
    "vehicle",
    "truck",
    "bus",
    "motorcycle",
    "cyclist",
    "pedestrian",
    "animal",
    "obstacle",
    "cone",
    "barrier",
    "ego_path",
    "left_lane",
    "right_lane",
    "periphery",
    "immediate",
    "near",
    "far",
    "static",
    "leading",
    "oncoming",
    "crossing",
    "cut_in",
    "certain",
    "keep_lane",
    "change_left",
    "turn_left",
    "change_right",
    "turn_right",
    "keep_speed",
    "yield",
    "follow",
    "unknown",
    // prompt words
    "system",
    "user",
    "assistant",
    "You",
    "are",
    "a",
    "driving",
    "planner",
    "the",
    "and",
    "of",
    "to",
    "is",
    "in",
    "ego",
    "speed",
    "accel",
    "yaw_rate",
    "command",
    "navigation",
    "m/s",
    "m/s2",
    "rad/s",
    "Answer",
    "with",
    "one",
    "line",
    "six",
    "lines",
    "S-CoT",
    "front",
    "camera",
    "image",
    "state",
];

/// The project tokenizer's `tokenizer.json` (Hugging Face format).
pub fn project_tokenizer_json() -> serde_json::Value {
    let mut vocab: Vec<(String, f64)> = vec![("<unk>".into(), 0.0)];
    for b in 0..=255u8 {
        vocab.push((format!("<0x{b:02X}>"), -20.0));
    }
    // Single characters: printable ASCII, newline, and the metaspace marker.
    for c in (0x21u8..=0x7e).map(char::from).chain(['\n', '▁']) {
        vocab.push((c.to_string(), -10.0));
    }
    let mut seen: std::collections::HashSet<String> = vocab.iter().map(|(t, _)| t.clone()).collect();
    for w in WORDS {
        // Whole words score far better than their characters, so they win the Viterbi.
        for t in [w.to_string(), format!("▁{w}")] {
            if seen.insert(t.clone()) {
                vocab.push((t, -1.0));
            }
        }
    }
    let mut added = Vec::new();
    for s in SPECIAL_TOKENS {
        let id = vocab.len() + added.len();
        added.push(serde_json::json!({
            "id": id, "content": s, "single_word": false, "lstrip": false,
            "rstrip": false, "normalized": false, "special": true
        }));
    }
    // Special tokens must also be in the model's vocabulary for ids to be stable.
    for s in SPECIAL_TOKENS {
        vocab.push((s.to_string(), 0.0));
    }
    serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": null,
        "pre_tokenizer": {"type": "Metaspace", "replacement": "▁", "prepend_scheme": "never", "split": true},
        "post_processor": null,
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": "▁"}, "content": " "},
            {"type": "ByteFallback"},
            {"type": "Fuse"}
        ]},
        "model": {"type": "Unigram", "unk_id": 0, "vocab": vocab, "byte_fallback": true}
    })
}

/// Largest `tokenizer.json` read (Qwen3's is about 11 MB).
pub const TOKENIZER_MAX_BYTES: u64 = 64 << 20;

/// A loaded `tokenizer.json`.
pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
}

impl std::fmt::Debug for Tokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokenizer").field("vocab_size", &self.vocab_size()).finish()
    }
}

impl Tokenizer {
    /// Loads a Hugging Face `tokenizer.json`: a regular file of at most
    /// [`TOKENIZER_MAX_BYTES`], checked before it is read (a FIFO, a device or a huge file is
    /// refused, named for what it is, instead of parsed for minutes).
    pub fn from_file(path: &Path) -> Result<Self, Error> {
        let text = crate::file::read_regular_text(path, TOKENIZER_MAX_BYTES).map_err(|e| {
            let reason = match e.kind() {
                std::io::ErrorKind::NotFound => "tokenizer.json is missing".to_string(),
                _ => format!("tokenizer.json {e}"),
            };
            Error::Checkpoint { path: path.to_path_buf(), reason }
        })?;
        let inner = text
            .parse::<tokenizers::Tokenizer>()
            .map_err(|e| Error::Tokenizer(format!("{}: {e}", path.display())))?;
        Ok(Self { inner })
    }

    /// Parses a tokenizer from JSON text.
    pub fn from_json(json: &str) -> Result<Self, Error> {
        let inner = json.parse::<tokenizers::Tokenizer>().map_err(|e| Error::Tokenizer(e.to_string()))?;
        Ok(Self { inner })
    }

    /// Builds a tokenizer from `tokenizer.json` already parsed (no second parse of the text).
    pub fn from_json_value(json: &serde_json::Value) -> Result<Self, Error> {
        use serde::Deserialize;
        let inner = tokenizers::Tokenizer::deserialize(json).map_err(|e| Error::Tokenizer(e.to_string()))?;
        Ok(Self { inner })
    }

    /// The project tokenizer.
    pub fn project() -> Self {
        Self::from_json(&project_tokenizer_json().to_string())
            .expect("the project tokenizer JSON is well formed")
    }

    /// Encodes text; special tokens written in the text become their ids, and no
    /// BOS/EOS is added (Qwen adds none).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, Error> {
        let enc = self.inner.encode(text, false).map_err(|e| Error::Tokenizer(e.to_string()))?;
        Ok(enc.get_ids().to_vec())
    }

    /// Decodes ids to text, optionally dropping special tokens.
    pub fn decode(&self, ids: &[u32], skip_special: bool) -> Result<String, Error> {
        self.inner.decode(ids, skip_special).map_err(|e| Error::Tokenizer(e.to_string()))
    }

    /// The id of a token (special or not), if the vocabulary has it.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// The id of a token, or an error naming it.
    pub fn require(&self, token: &str) -> Result<u32, Error> {
        self.token_id(token)
            .ok_or_else(|| Error::Tokenizer(format!("token `{token}` is not in the vocabulary")))
    }

    /// Vocabulary size including added tokens.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tokenizer_json_that_is_not_a_regular_file_or_too_large_is_named_before_it_is_read() {
        let dir = std::env::temp_dir().join(format!("dualpath-tok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let fifo = dir.join("tokenizer.json");
        let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: mkfifo on a NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = Tokenizer::from_file(&fifo).unwrap_err().to_string();
        assert!(e.contains("is a FIFO"), "{e}");
        std::fs::remove_file(&fifo).unwrap();
        std::fs::File::create(&fifo).unwrap().set_len(TOKENIZER_MAX_BYTES + 1).unwrap();
        let e = Tokenizer::from_file(&fifo).unwrap_err().to_string();
        assert!(e.contains("over the limit"), "{e}");
        std::fs::remove_file(&fifo).unwrap();
        let e = Tokenizer::from_file(&fifo).unwrap_err().to_string();
        assert!(e.contains("tokenizer.json is missing"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn project_tokenizer_round_trips_scot_text_and_unknown_bytes() {
        let tok = Tokenizer::project();
        let text = "environment: weather=clear; lighting=day; visibility=good; signal=none; zone=none\n\
                    critical_objects: pedestrian(region=ego_path, distance=near, motion=crossing, certainty=certain)\n\
                    reasoning: Pedestrian ahead — slow down, ünïcode 42!\n\
                    action: lateral=straight; longitudinal=decelerate";
        let ids = tok.encode(text).unwrap();
        assert_eq!(tok.decode(&ids, false).unwrap(), text);
        // Whole words are single tokens.
        let ids = tok.encode("action: lateral=straight").unwrap();
        assert!(ids.contains(&tok.require("▁lateral").unwrap()));
        assert!(ids.contains(&tok.require("straight").unwrap()));
    }

    #[test]
    fn special_tokens_are_matched_in_text_and_skippable() {
        let tok = Tokenizer::project();
        let ids = tok
            .encode("<|im_start|>user\n<|vision_start|><|image_pad|><|image_pad|><|vision_end|>hi<|im_end|>")
            .unwrap();
        let pad = tok.require("<|image_pad|>").unwrap();
        assert_eq!(ids.iter().filter(|&&i| i == pad).count(), 2);
        assert_eq!(ids[0], tok.require("<|im_start|>").unwrap());
        assert_eq!(*ids.last().unwrap(), tok.require("<|im_end|>").unwrap());
        assert_eq!(tok.decode(&ids, true).unwrap(), "user\nhi");
    }
}
