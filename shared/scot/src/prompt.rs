//! The fast and slow prompt templates (Qwen chat format) and their rendering.
//!
//! The prompt belongs to the decoder contract: the slow template names the six S-CoT
//! lines, the fast one the action line. It lives here, with no model code and no I/O,
//! so the runtime (through `dualpath-qwen3vl`, which reads template files) and the
//! Python training script (through the bindings in `python/`) render one way.
//!
//! Templates live in `configs/prompts/{fast,slow}.txt`; the built-in copies are those
//! files. Placeholders: `{image}` (replaced by `<|vision_start|>`, one `<|image_pad|>`
//! per visual token, `<|vision_end|>`), `{speed_mps}`, `{accel_mps2}`,
//! `{yaw_rate_rps}` and `{command}`. The template ends with the assistant turn opened,
//! so decoding starts the answer; it stops on `<|im_end|>` (and the fast decoder also
//! after its one action line).

use serde::{Deserialize, Serialize};

use crate::vocab::DecodePath;

/// Built-in fast template (`configs/prompts/fast.txt`).
pub const FAST_TEMPLATE: &str = include_str!("../../../configs/prompts/fast.txt");
/// Built-in slow template (`configs/prompts/slow.txt`).
pub const SLOW_TEMPLATE: &str = include_str!("../../../configs/prompts/slow.txt");

/// A Jinja chat template for `tokenizer_config.json`, the Qwen chat layout with images
/// as `<|vision_start|><|image_pad|><|vision_end|>` (the processor expands the pad).
/// [`PromptTemplate::chat_messages`] gives the messages it renders back to the prompt.
pub const CHAT_TEMPLATE: &str = "{% for message in messages %}<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}{% else %}{% for part in message['content'] %}{% if part['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}";

/// The placeholders every template must have.
pub const PLACEHOLDERS: [&str; 5] = ["{image}", "{speed_mps}", "{accel_mps2}", "{yaw_rate_rps}", "{command}"];

const IM_START: &str = "<|im_start|>";
const IM_END: &str = "<|im_end|>";
/// What [`CHAT_TEMPLATE`] writes after the last message with `add_generation_prompt`.
const GENERATION_PROMPT: &str = "<|im_start|>assistant\n";
/// One image as the chat template writes it: a single pad, which the processor expands.
const IMAGE_SPAN: &str = "<|vision_start|><|image_pad|><|vision_end|>";

/// Ego state as the scenes file gives it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EgoState {
    /// Speed in m/s.
    pub speed_mps: f64,
    /// Longitudinal acceleration in m/s^2.
    pub accel_mps2: f64,
    /// Yaw rate in rad/s.
    pub yaw_rate_rps: f64,
}

/// Why a text is not a usable prompt template.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PromptError {
    /// A placeholder of [`PLACEHOLDERS`] is absent.
    #[error("prompt template lacks {0}")]
    MissingPlaceholder(&'static str),
    /// `{image}` appears more than once.
    #[error("prompt template must have exactly one {{image}}")]
    ImageCount,
    /// The rendered prompt is not a sequence of chat messages that [`CHAT_TEMPLATE`]
    /// renders back to it (with the generation prompt).
    #[error("prompt template is not in the Qwen chat layout: {0}")]
    NotChatLayout(&'static str),
}

/// A prompt template.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptTemplate {
    text: String,
}

/// One part of a chat message's content.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ContentPart {
    /// Text, as written.
    Text(String),
    /// The image: the processor puts one pad per visual token here.
    Image,
}

/// One chat message: a role (`system`, `user`) and its content parts in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChatMessage {
    /// The role after `<|im_start|>`.
    pub role: String,
    /// The content; text parts are never empty.
    pub content: Vec<ContentPart>,
}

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
    pub fn parse(text: &str) -> Result<Self, PromptError> {
        for p in PLACEHOLDERS {
            if !text.contains(p) {
                return Err(PromptError::MissingPlaceholder(p));
            }
        }
        if text.matches("{image}").count() != 1 {
            return Err(PromptError::ImageCount);
        }
        Ok(Self { text: text.to_string() })
    }

    /// The template text.
    pub fn text(&self) -> &str {
        &self.text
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

    /// The prompt as chat messages, for trainers that apply the checkpoint's chat
    /// template themselves (TRL's GRPO): [`CHAT_TEMPLATE`] with the generation prompt
    /// renders them to exactly [`Self::render`] with one image token, and the processor
    /// then expands the pad. Fails when the template is not in that layout.
    pub fn chat_messages(&self, ego: &EgoState, command: &str) -> Result<Vec<ChatMessage>, PromptError> {
        // Split the rendered text, not the template, so that the messages hold exactly
        // what `render` writes.
        let text = self.render(ego, command, 1);
        let mut rest = text.as_str();
        let mut messages = Vec::new();
        while rest != GENERATION_PROMPT {
            let message = rest.strip_prefix(IM_START).ok_or(PromptError::NotChatLayout(
                "text outside the messages, or no generation prompt `<|im_start|>assistant\\n` at the end",
            ))?;
            let (role, after) = message
                .split_once('\n')
                .ok_or(PromptError::NotChatLayout("no line break after a message's role"))?;
            if role.is_empty() || !role.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                return Err(PromptError::NotChatLayout("a message's role is not one word"));
            }
            let (body, after) =
                after.split_once(IM_END).ok_or(PromptError::NotChatLayout("a message without <|im_end|>"))?;
            if body.contains(IM_START) {
                return Err(PromptError::NotChatLayout("a message opened inside another"));
            }
            rest = after
                .strip_prefix('\n')
                .ok_or(PromptError::NotChatLayout("no line break after a message's <|im_end|>"))?;
            let mut content = Vec::new();
            for (i, piece) in body.split(IMAGE_SPAN).enumerate() {
                if i > 0 {
                    content.push(ContentPart::Image);
                }
                if !piece.is_empty() {
                    content.push(ContentPart::Text(piece.to_string()));
                }
            }
            messages.push(ChatMessage { role: role.to_string(), content });
        }
        Ok(messages)
    }
}

/// What [`CHAT_TEMPLATE`] renders for `messages` with the generation prompt: the layout
/// [`PromptTemplate::chat_messages`] inverts.
pub fn chat_layout(messages: &[ChatMessage]) -> String {
    let mut out = String::new();
    for m in messages {
        out.push_str(IM_START);
        out.push_str(&m.role);
        out.push('\n');
        for part in &m.content {
            match part {
                ContentPart::Text(t) => out.push_str(t),
                ContentPart::Image => out.push_str(IMAGE_SPAN),
            }
        }
        out.push_str(IM_END);
        out.push('\n');
    }
    out.push_str(GENERATION_PROMPT);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const EGO: EgoState = EgoState { speed_mps: 8.2, accel_mps2: -0.3, yaw_rate_rps: 0.01 };

    #[test]
    fn builtins_parse_and_render_every_placeholder() {
        for &kind in DecodePath::ALL {
            let t = PromptTemplate::builtin(kind);
            assert_eq!(PromptTemplate::parse(t.text()).unwrap(), t);
            let s = t.render(&EGO, "left", 6);
            assert!(s.starts_with("<|im_start|>system\n"));
            assert!(s.ends_with("<|im_start|>assistant\n"));
            assert!(s.contains("speed=8.200 m/s; accel=-0.300 m/s2; yaw_rate=0.010 rad/s"), "{s}");
            assert!(s.contains("navigation command: left<|im_end|>"));
            let image = format!("<|vision_start|>{}<|vision_end|>", "<|image_pad|>".repeat(6));
            assert_eq!(s.matches(&image).count(), 1);
            assert!(!s.contains('{'), "a placeholder left: {s}");
        }
    }

    #[test]
    fn numbers_have_three_decimals() {
        let t = PromptTemplate::builtin(DecodePath::Fast);
        let ego =
            EgoState { speed_mps: 9.560439293403503, accel_mps2: -0.5745616527902194, yaw_rate_rps: 0.0 };
        assert!(t
            .render(&ego, "unknown", 0)
            .contains("speed=9.560 m/s; accel=-0.575 m/s2; yaw_rate=0.000 rad/s"));
    }

    #[test]
    fn bad_templates_name_what_is_wrong() {
        assert_eq!(PromptTemplate::parse("no placeholders"), Err(PromptError::MissingPlaceholder("{image}")));
        let twice = format!("{FAST_TEMPLATE}{{image}}");
        assert_eq!(PromptTemplate::parse(&twice), Err(PromptError::ImageCount));
        let no_command = FAST_TEMPLATE.replace("{command}", "left");
        assert_eq!(
            PromptTemplate::parse(&no_command).unwrap_err().to_string(),
            "prompt template lacks {command}"
        );
        assert_eq!(PromptError::ImageCount.to_string(), "prompt template must have exactly one {image}");
    }

    #[test]
    fn chat_messages_render_back_to_the_prompt() {
        for &kind in DecodePath::ALL {
            let t = PromptTemplate::builtin(kind);
            let messages = t.chat_messages(&EGO, "right").unwrap();
            assert_eq!(chat_layout(&messages), t.render(&EGO, "right", 1));
            let roles: Vec<&str> = messages.iter().map(|m| m.role.as_str()).collect();
            assert_eq!(roles, ["system", "user"]);
            assert_eq!(messages[1].content[0], ContentPart::Image);
            let ContentPart::Text(after) = &messages[1].content[1] else { panic!("{messages:?}") };
            assert!(after.starts_with("\nego state: speed=8.200 m/s"), "{after}");
        }
    }

    #[test]
    fn a_template_outside_the_chat_layout_has_no_messages() {
        let plain =
            PromptTemplate::parse("{image} {speed_mps} {accel_mps2} {yaw_rate_rps} {command}").unwrap();
        assert!(matches!(plain.chat_messages(&EGO, "left"), Err(PromptError::NotChatLayout(_))));
        let no_generation_prompt =
            PromptTemplate::parse(FAST_TEMPLATE.trim_end_matches("<|im_start|>assistant\n"));
        let e = no_generation_prompt.unwrap().chat_messages(&EGO, "left").unwrap_err();
        assert!(e.to_string().contains("generation prompt"), "{e}");
    }
}
