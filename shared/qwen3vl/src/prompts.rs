//! The fast and slow prompt templates (Qwen chat format) and their rendering.
//!
//! Templates live in `configs/prompts/{fast,slow}.txt`; the built-in copies are those
//! files. Placeholders: `{image}` (replaced by `<|vision_start|>`, one `<|image_pad|>`
//! per visual token, `<|vision_end|>`), `{speed_mps}`, `{accel_mps2}`,
//! `{yaw_rate_rps}` and `{command}`. The template ends with the assistant turn opened,
//! so decoding starts the answer; it stops on `<|im_end|>` (and the fast decoder also
//! after its one action line).

use std::path::Path;

use dualpath_scot::DecodePath;

use crate::Error;

/// Built-in fast template (`configs/prompts/fast.txt`).
pub const FAST_TEMPLATE: &str = include_str!("../../../configs/prompts/fast.txt");
/// Built-in slow template (`configs/prompts/slow.txt`).
pub const SLOW_TEMPLATE: &str = include_str!("../../../configs/prompts/slow.txt");

/// A Jinja chat template for `tokenizer_config.json`, the Qwen chat layout with images
/// as `<|vision_start|><|image_pad|><|vision_end|>` (the processor expands the pad).
pub const CHAT_TEMPLATE: &str = "{% for message in messages %}<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}{% else %}{% for part in message['content'] %}{% if part['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}";

/// Ego state as the scenes file gives it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EgoState {
    /// Speed in m/s.
    pub speed_mps: f64,
    /// Longitudinal acceleration in m/s^2.
    pub accel_mps2: f64,
    /// Yaw rate in rad/s.
    pub yaw_rate_rps: f64,
}

/// Largest prompt template file read (the built-in ones are under 2 KiB).
pub const TEMPLATE_MAX_BYTES: u64 = 64 * 1024;

/// A prompt template.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptTemplate {
    text: String,
}

const PLACEHOLDERS: [&str; 5] = ["{image}", "{speed_mps}", "{accel_mps2}", "{yaw_rate_rps}", "{command}"];

impl PromptTemplate {
    /// The built-in template of a decoder: fast (one action line) or slow (the six-line S-CoT).
    pub fn builtin(path: DecodePath) -> Self {
        Self {
            text: match path {
                DecodePath::Fast => FAST_TEMPLATE,
                DecodePath::Slow => SLOW_TEMPLATE,
            }
            .to_string(),
        }
    }

    /// Parses template text; each placeholder must appear, `{image}` exactly once.
    pub fn parse(text: &str) -> Result<Self, Error> {
        for p in PLACEHOLDERS {
            if !text.contains(p) {
                return Err(Error::Config(format!("prompt template lacks {p}")));
            }
        }
        if text.matches("{image}").count() != 1 {
            return Err(Error::Config("prompt template must have exactly one {image}".into()));
        }
        Ok(Self { text: text.to_string() })
    }

    /// Reads a template file (a regular file of at most [`TEMPLATE_MAX_BYTES`]).
    pub fn from_file(path: &Path) -> Result<Self, Error> {
        let text =
            crate::file::read_regular_text(path, TEMPLATE_MAX_BYTES).map_err(|e| Error::io(path, e))?;
        Self::parse(&text).map_err(|e| Error::Config(format!("{}: {e}", path.display())))
    }

    /// Renders the prompt for `image_tokens` visual tokens (grid t*h*w / merge^2).
    /// Numbers use three decimals so equal states render to equal text.
    pub fn render(&self, ego: &EgoState, command: &str, image_tokens: usize) -> String {
        let image = format!("<|vision_start|>{}<|vision_end|>", "<|image_pad|>".repeat(image_tokens));
        self.text
            .replace("{speed_mps}", &format!("{:.3}", ego.speed_mps))
            .replace("{accel_mps2}", &format!("{:.3}", ego.accel_mps2))
            .replace("{yaw_rate_rps}", &format!("{:.3}", ego.yaw_rate_rps))
            .replace("{command}", command)
            .replace("{image}", &image)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tokenizer::Tokenizer;

    #[test]
    fn a_template_that_is_not_a_regular_file_is_refused() {
        let e = PromptTemplate::from_file(Path::new("/dev/zero")).unwrap_err();
        assert!(e.to_string().contains("character device"), "{e}");
    }

    #[test]
    fn builtins_parse_and_render_to_the_qwen_chat_layout() {
        let tok = Tokenizer::project();
        for &kind in DecodePath::ALL {
            let t = PromptTemplate::builtin(kind);
            PromptTemplate::parse(FAST_TEMPLATE).unwrap();
            let ego = EgoState { speed_mps: 8.2, accel_mps2: -0.3, yaw_rate_rps: 0.01 };
            let s = t.render(&ego, "left", 6);
            assert!(s.starts_with("<|im_start|>system\n"));
            assert!(s.ends_with("<|im_start|>assistant\n"));
            assert!(s.contains("speed=8.200 m/s") && s.contains("command: left"));
            let ids = tok.encode(&s).unwrap();
            let pad = tok.require("<|image_pad|>").unwrap();
            assert_eq!(ids.iter().filter(|&&i| i == pad).count(), 6);
            let vs = tok.require("<|vision_start|>").unwrap();
            let at = ids.iter().position(|&i| i == vs).unwrap();
            assert!(ids[at + 1..at + 7].iter().all(|&i| i == pad));
        }
        assert!(PromptTemplate::parse("no placeholders").is_err());
    }
}
