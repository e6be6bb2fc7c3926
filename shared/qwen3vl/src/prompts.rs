//! The prompt templates: the text and its rendering are `dualpath_scot::prompt` (no model
//! code, so the Python bindings share them without candle); this module reads template
//! files, which the contract crate may not do.

use std::path::Path;

pub use dualpath_scot::prompt::{
    chat_layout, ChatMessage, ContentPart, EgoState, PromptError, PromptTemplate, CHAT_TEMPLATE,
    FAST_TEMPLATE, PLACEHOLDERS, SLOW_TEMPLATE,
};

use crate::Error;

/// Largest prompt template file read (the built-in ones are under 2 KiB).
pub const TEMPLATE_MAX_BYTES: u64 = 64 * 1024;

/// Reads a template file (a regular file of at most [`TEMPLATE_MAX_BYTES`]) and parses it.
pub fn read_template(path: &Path) -> Result<PromptTemplate, Error> {
    let text = crate::file::read_regular_text(path, TEMPLATE_MAX_BYTES).map_err(|e| Error::io(path, e))?;
    PromptTemplate::parse(&text).map_err(|e| Error::Config(format!("{}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tokenizer::Tokenizer;
    use dualpath_scot::DecodePath;

    #[test]
    fn a_template_that_is_not_a_regular_file_is_refused() {
        let e = read_template(Path::new("/dev/zero")).unwrap_err();
        assert!(e.to_string().contains("character device"), "{e}");
    }

    #[test]
    fn a_template_file_is_read_and_a_bad_one_named() {
        let dir = std::env::temp_dir().join(format!("dualpath-prompts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("fast.txt");
        std::fs::write(&good, FAST_TEMPLATE).unwrap();
        assert_eq!(read_template(&good).unwrap(), PromptTemplate::builtin(DecodePath::Fast));
        let bad = dir.join("bad.txt");
        std::fs::write(&bad, "no placeholders").unwrap();
        let e = read_template(&bad).unwrap_err().to_string();
        assert!(e.contains("bad.txt: prompt template lacks {image}"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn builtins_render_to_the_qwen_chat_layout_tokens() {
        let tok = Tokenizer::project();
        for &kind in DecodePath::ALL {
            let t = PromptTemplate::builtin(kind);
            let ego = EgoState { speed_mps: 8.2, accel_mps2: -0.3, yaw_rate_rps: 0.01 };
            let s = t.render(&ego, "left", 6);
            let ids = tok.encode(&s).unwrap();
            let pad = tok.require("<|image_pad|>").unwrap();
            assert_eq!(ids.iter().filter(|&&i| i == pad).count(), 6);
            let vs = tok.require("<|vision_start|>").unwrap();
            let at = ids.iter().position(|&i| i == vs).unwrap();
            assert!(ids[at + 1..at + 7].iter().all(|&i| i == pad));
        }
    }
}
