//! Stage 4: the feature maps + the frame's prompt -> answer text. The fast decoder answers with
//! one action line, the slow decoder with the six-line S-CoT; both are the planner's Qwen3-VL
//! text model with the frame's visual embeddings and DeepStack levels injected, greedy, ending
//! at `<|im_end|>` (the fast one also at its first line break). Decoding checks a cancel hook
//! between tokens, so a frame past its deadline stops costing compute.

use candle_core::Device;
use dualpath_qwen3vl::prompts::PromptTemplate;
use dualpath_qwen3vl::text::sample;
use dualpath_qwen3vl::tokenizer::Tokenizer;
use dualpath_qwen3vl::{Checkpoint, GenerateOptions, TextModel};
use dualpath_scot::DecodePath;

use crate::config::PipelineConfig;
use crate::fault::GARBAGE_TEXT;
use crate::stage::{Cancelled, DecodeInput, Stage};
use crate::PipelineError;

/// What one decode produced.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodeResult {
    /// Answer text (special tokens removed, trimmed).
    pub text: String,
    /// Tokens generated.
    pub tokens: usize,
    /// The cancel hook stopped it.
    pub cancelled: bool,
}

/// A fast or slow decoder.
#[derive(Debug)]
pub struct Decoder {
    kind: DecodePath,
    text: TextModel,
    tokenizer: Tokenizer,
    template: PromptTemplate,
    opts: GenerateOptions,
    image_tokens_per_merge: usize,
}

impl Decoder {
    /// Loads the planner's text model, tokenizer and the kind's prompt template.
    pub fn load(config: &PipelineConfig, kind: DecodePath) -> Result<Decoder, PipelineError> {
        let device = Device::Cpu;
        let ck = Checkpoint::load(&config.planner_dir(), &device, candle_core::DType::F32)?;
        let text = TextModel::load(&ck.weights, &ck.config, &device)?;
        let tokenizer = ck.tokenizer()?;
        let (prompt, max_new) = match kind {
            DecodePath::Fast => (&config.decoder.fast_prompt, config.decoder.fast_max_new_tokens),
            DecodePath::Slow => (&config.decoder.slow_prompt, config.decoder.slow_max_new_tokens),
        };
        let template = match prompt {
            Some(p) => PromptTemplate::from_file(&config.resolve(p))?,
            None => PromptTemplate::builtin(kind),
        };
        let stop = tokenizer.require("<|im_end|>")?;
        let merge = ck.config.vision_config.spatial_merge_size;
        Ok(Decoder {
            kind,
            text,
            tokenizer,
            template,
            opts: GenerateOptions {
                max_new_tokens: max_new,
                stop_tokens: vec![stop],
                ..GenerateOptions::default()
            },
            image_tokens_per_merge: merge * merge,
        })
    }
}

impl Stage for Decoder {
    type Input = DecodeInput;
    type Output = DecodeResult;

    /// Decodes the answer for the frame over its feature maps; `cancelled` is polled between
    /// tokens.
    fn work(&mut self, i: DecodeInput, cancelled: Cancelled) -> Result<DecodeResult, PipelineError> {
        i.features.check_finite()?;
        let (frame, grid) = (&i.frame, i.features.grid);
        let image_tokens = grid.iter().product::<usize>() / self.image_tokens_per_merge;
        let prompt = self.template.render(&frame.ego, frame.command.name(), image_tokens);
        let ids = self.tokenizer.encode(&prompt)?;
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(self.opts.seed);
        let mut logits = self.text.prefill_last(&ids, Some((&i.features.vision, &[grid])))?;
        let mut tokens: Vec<u32> = Vec::new();
        let mut was_cancelled = false;
        while tokens.len() < self.opts.max_new_tokens {
            if cancelled() {
                was_cancelled = true;
                break;
            }
            let tok = sample(&logits, &self.opts, &mut rng)?;
            if self.opts.stop_tokens.contains(&tok) {
                break;
            }
            tokens.push(tok);
            if self.kind == DecodePath::Fast && self.tokenizer.decode(&tokens, true)?.contains('\n') {
                break;
            }
            if tokens.len() == self.opts.max_new_tokens {
                break;
            }
            logits = self.text.decode_step(tok)?;
        }
        let mut text = self.tokenizer.decode(&tokens, true)?;
        if self.kind == DecodePath::Fast {
            text.truncate(text.find('\n').unwrap_or(text.len()));
        }
        Ok(DecodeResult { text: text.trim().to_string(), tokens: tokens.len(), cancelled: was_cancelled })
    }

    /// The junk replaces the answer; no time is spent decoding it.
    fn garbage(&self) -> Option<DecodeResult> {
        Some(DecodeResult { text: GARBAGE_TEXT.to_string(), tokens: 0, cancelled: false })
    }
}
