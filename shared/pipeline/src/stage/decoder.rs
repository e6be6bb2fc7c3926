//! Stage 4: the feature maps + the frame's prompt -> answer text. The fast decoder answers with
//! one action line, the slow decoder with the six-line S-CoT; both are the planner's Qwen3-VL
//! text model with the frame's visual embeddings and DeepStack levels injected, greedy, ending
//! at `<|im_end|>` (the fast one also at its first line break). Decoding checks a cancel hook
//! between tokens, so a frame past its deadline stops costing compute. With `[decoder]
//! slow_samples` above 1 the slow decoder also samples more S-CoTs from the same prefill and
//! answers with the voted one.
//!
//! With `[decoder] constrain` on, each step samples only the tokens the answer's grammar
//! allows next (`dualpath-constrain`), and with the rules on, a slow answer's intention and
//! action are held to what passes the nine rules for the facts it wrote.
//!
//! The KV cache is allocated once, at load, for the longest prompt the pixel budget allows
//! plus the answer's budget (`[decoder] max_context_tokens` overrides it).

use std::sync::Arc;

use dualpath_constrain::{Grammars, OutputConstraint};
use dualpath_qwen3vl::prompts::{read_template, EgoState, PromptTemplate};
use dualpath_qwen3vl::text::{sample, sample_values};
use dualpath_qwen3vl::tokenizer::Tokenizer;
use dualpath_qwen3vl::{Checkpoint, GenerateOptions, TextModel};
use dualpath_scot::{parse_output, DecodePath, MetaAction};

use crate::config::{Constrain, PipelineConfig};
use crate::fault::GARBAGE_TEXT;
use crate::scene::{ACCEL_BOUNDS_MPS2, SPEED_BOUNDS_MPS, YAW_RATE_BOUNDS_RPS};
use crate::stage::preprocess::Preprocessor;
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
    tokenizer: Arc<Tokenizer>,
    template: PromptTemplate,
    opts: GenerateOptions,
    image_tokens_per_merge: usize,
    grammars: Option<Grammars>,
    rules: bool,
    samples: Samples,
}

/// What the fast and slow decoders both read besides the weights.
struct Shared {
    tokenizer: Arc<Tokenizer>,
    grammars: Option<Grammars>,
    merge: usize,
    /// The most image tokens `[preprocess] max_pixels` allows.
    max_image_tokens: usize,
}

impl Shared {
    /// Loads the text model with a KV cache for `kind`'s `template`, the tokenizer (its
    /// special tokens checked against config.json) and, when constrained, compiles the
    /// grammars.
    fn load(
        config: &PipelineConfig,
        kind: DecodePath,
        template: &PromptTemplate,
    ) -> Result<(TextModel, Shared), PipelineError> {
        let device = config.compute.decoder_device().open()?;
        let ck = Checkpoint::load(&config.planner_dir(), &device, config.compute.dtype.dtype())?;
        // The grammars build their token table from the same file: read and parsed once.
        let (tokenizer, tokenizer_json) = match config.decoder.constrain {
            Constrain::None => (ck.tokenizer()?, None),
            Constrain::Grammar | Constrain::GrammarRules => {
                let (tok, json) = ck.tokenizer_and_json()?;
                (tok, Some(json))
            }
        };
        let tokenizer = Arc::new(tokenizer);
        let merge = ck.config.vision_config.spatial_merge_size;
        let image = Preprocessor::load(config)?.image_config().clone();
        let factor = image.patch_size * merge;
        let max_image_tokens = image.max_pixels / (factor * factor).max(1);
        let grammars = match tokenizer_json {
            None => None,
            Some(json) => {
                let end = tokenizer.require("<|im_end|>")?;
                let vocab = ck.config.text_config.vocab_size;
                let g = Grammars::new(&json, vocab, end)
                    .map_err(|e| PipelineError::Model(format!("{}: {e}", ck.dir.display())))?;
                Some(g)
            }
        };
        let shared = Shared { tokenizer, grammars, merge, max_image_tokens };
        let capacity = shared.context_tokens(config, kind, template)?;
        let mut text = TextModel::load(&ck.weights, &ck.config, &device, capacity)?;
        text.quantize(config.compute.text_weights)?;
        tracing::info!(
            decoder = ?kind,
            kv_cache_tokens = capacity,
            constrain = ?config.decoder.constrain,
            device = %config.compute.decoder_device(),
            dtype = %config.compute.dtype,
            text_weights = %config.compute.text_weights,
            "text model loaded"
        );
        Ok((text, shared))
    }

    /// The KV cache size of `kind`'s decoder: `[decoder] max_context_tokens`, else its
    /// `template` rendered with the widest ego state and the most image tokens the pixel
    /// budget allows, plus the answer's token budget.
    fn context_tokens(
        &self,
        config: &PipelineConfig,
        kind: DecodePath,
        template: &PromptTemplate,
    ) -> Result<usize, PipelineError> {
        if let Some(n) = config.decoder.max_context_tokens {
            return Ok(n);
        }
        let widest = EgoState {
            speed_mps: SPEED_BOUNDS_MPS.1,
            accel_mps2: ACCEL_BOUNDS_MPS2.0,
            yaw_rate_rps: YAW_RATE_BOUNDS_RPS.0,
        };
        let prompt = template.render(&widest, "straight", 0);
        // Each image token is one id; the text around it is encoded as it will be.
        Ok(self.tokenizer.encode(&prompt)?.len() + self.max_image_tokens + answer_budget(config, kind))
    }
}

/// The most tokens `kind`'s answer may have.
fn answer_budget(config: &PipelineConfig, kind: DecodePath) -> usize {
    match kind {
        DecodePath::Fast => config.decoder.fast_max_new_tokens,
        DecodePath::Slow => config.decoder.slow_max_new_tokens,
    }
}

fn template(config: &PipelineConfig, kind: DecodePath) -> Result<PromptTemplate, PipelineError> {
    let prompt = match kind {
        DecodePath::Fast => &config.decoder.fast_prompt,
        DecodePath::Slow => &config.decoder.slow_prompt,
    };
    Ok(match prompt {
        Some(p) => read_template(&config.resolve(p))?,
        None => PromptTemplate::builtin(kind),
    })
}

impl Decoder {
    /// Loads the planner's text model, tokenizer and the kind's prompt template.
    pub fn load(config: &PipelineConfig, kind: DecodePath) -> Result<Decoder, PipelineError> {
        let template = template(config, kind)?;
        let (text, shared) = Shared::load(config, kind, &template)?;
        Decoder::new(config, kind, text, &shared, template)
    }

    /// The fast and the slow decoder over one copy of the weights, each with its own KV
    /// cache (`[decoder] layout = "shared"`).
    pub fn load_pair(config: &PipelineConfig) -> Result<(Decoder, Decoder), PipelineError> {
        let (fast_template, slow_template) =
            (template(config, DecodePath::Fast)?, template(config, DecodePath::Slow)?);
        let (fast_text, shared) = Shared::load(config, DecodePath::Fast, &fast_template)?;
        let slow_tokens = shared.context_tokens(config, DecodePath::Slow, &slow_template)?;
        let slow_text = fast_text.fork(slow_tokens)?;
        tracing::info!(kv_cache_tokens = slow_tokens, "slow role forked over the same weights");
        let fast = Decoder::new(config, DecodePath::Fast, fast_text, &shared, fast_template)?;
        let slow = Decoder::new(config, DecodePath::Slow, slow_text, &shared, slow_template)?;
        Ok((fast, slow))
    }

    fn new(
        config: &PipelineConfig,
        kind: DecodePath,
        text: TextModel,
        shared: &Shared,
        template: PromptTemplate,
    ) -> Result<Decoder, PipelineError> {
        let stop = shared.tokenizer.require("<|im_end|>")?;
        Ok(Decoder {
            kind,
            text,
            tokenizer: shared.tokenizer.clone(),
            template,
            opts: GenerateOptions {
                max_new_tokens: answer_budget(config, kind),
                stop_tokens: vec![stop],
                ..GenerateOptions::default()
            },
            image_tokens_per_merge: shared.merge * shared.merge,
            grammars: shared.grammars.clone(),
            rules: config.decoder.constrain == Constrain::GrammarRules,
            samples: Samples {
                count: if kind == DecodePath::Slow { config.decoder.slow_samples } else { 1 },
                temperature: config.decoder.slow_temperature,
                top_p: config.decoder.slow_top_p,
            },
        })
    }

    /// Which path this decoder answers for.
    pub fn kind(&self) -> DecodePath {
        self.kind
    }

    /// Samples the next token: under the constraint's mask when there is one.
    fn next_token(
        logits: &candle_core::Tensor,
        opts: &GenerateOptions,
        constraint: Option<&mut OutputConstraint>,
        rng: &mut rand::rngs::StdRng,
    ) -> Result<u32, PipelineError> {
        match constraint {
            None => Ok(sample(logits, opts, rng)?),
            Some(c) => {
                let mut v: Vec<f32> = logits.to_vec1()?;
                c.mask(&mut v).map_err(|e| PipelineError::Stage(e.to_string()))?;
                Ok(sample_values(&v, opts, rng)?)
            }
        }
    }

    /// One answer, from the prompt's last `logits` onwards (the prompt is in the KV cache).
    fn answer(
        &mut self,
        mut logits: candle_core::Tensor,
        opts: &GenerateOptions,
        cancelled: &mut Cancelled,
    ) -> Result<DecodeResult, PipelineError> {
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(opts.seed);
        let mut constraint = self.grammars.as_ref().map(|g| g.start(self.kind, self.rules));
        let mut tokens: Vec<u32> = Vec::new();
        let mut was_cancelled = false;
        // An unconstrained fast answer ends at its first line break; the grammar offers none.
        let watch_line_break = constraint.is_none() && self.kind == DecodePath::Fast;
        while tokens.len() < opts.max_new_tokens {
            if cancelled() {
                was_cancelled = true;
                break;
            }
            let tok = Self::next_token(&logits, opts, constraint.as_mut(), &mut rng)?;
            if opts.stop_tokens.contains(&tok) {
                break;
            }
            tokens.push(tok);
            if let Some(c) = constraint.as_mut() {
                c.advance(tok).map_err(|e| PipelineError::Stage(e.to_string()))?;
            }
            if watch_line_break && self.tokenizer.decode(&tokens, true)?.contains('\n') {
                break;
            }
            if tokens.len() == opts.max_new_tokens {
                break;
            }
            logits = self.text.decode_step(tok)?;
        }
        if let Some(c) = &constraint {
            tracing::debug!(rule_safe = ?c.rule_safe(), tokens = tokens.len(), "constrained answer");
        }
        let mut text = self.tokenizer.decode(&tokens, true)?;
        if self.kind == DecodePath::Fast {
            text.truncate(text.find('\n').unwrap_or(text.len()));
        }
        Ok(DecodeResult { text: text.trim().to_string(), tokens: tokens.len(), cancelled: was_cancelled })
    }
}

/// How many answers a decoder writes per frame, and how the ones after the first are sampled.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Samples {
    /// 1 for the fast decoder; `[decoder] slow_samples` for the slow one.
    count: usize,
    temperature: f64,
    top_p: f64,
}

impl Samples {
    /// Answer `k`'s options: the first is greedy, so one sample is the plain decoder; the
    /// others draw at the set temperature, each from its own seed, so a frame's answers are
    /// the same on every run.
    fn options(&self, base: &GenerateOptions, k: usize) -> GenerateOptions {
        if k == 0 {
            return base.clone();
        }
        GenerateOptions {
            temperature: self.temperature,
            top_p: self.top_p,
            seed: base.seed + k as u64,
            ..base.clone()
        }
    }
}

/// The answer the frame gets from several of one prompt (self-consistency): the action most
/// answers that parse end with, ties to the earliest (the greedy one first), and the text of
/// the earliest answer with that action, so the S-CoT returned is one the model wrote whole
/// and its action is its own. With no answer that parses, the first answer stands (the
/// validation gate then sees what it is). A cancelled answer does not vote; the frame is
/// cancelled only when no answer finished. `tokens` counts every answer's tokens: that is
/// the compute spent.
fn vote(mut answers: Vec<DecodeResult>) -> DecodeResult {
    // One answer (every fast frame, a greedy slow one) has nothing to vote on: no parse on
    // that path, the gate parses it once.
    if answers.len() == 1 {
        return answers.remove(0);
    }
    let tokens = answers.iter().map(|a| a.tokens).sum();
    let finished: Vec<&DecodeResult> = answers.iter().filter(|a| !a.cancelled).collect();
    let actions: Vec<Option<MetaAction>> =
        finished.iter().map(|a| parse_output(&a.text).ok().map(|o| o.action())).collect();
    let count = |x: MetaAction| actions.iter().filter(|a| **a == Some(x)).count();
    // max_by_key keeps the last of equal keys: rank by (count, earliness).
    let chosen = actions
        .iter()
        .enumerate()
        .filter_map(|(k, a)| a.map(|a| (k, count(a))))
        .max_by_key(|&(k, n)| (n, std::cmp::Reverse(k)))
        .map(|(k, _)| finished[k]);
    let pick = chosen.or(finished.first().copied()).unwrap_or(&answers[0]);
    DecodeResult { text: pick.text.clone(), tokens, cancelled: finished.is_empty() }
}

impl Stage for Decoder {
    type Input = DecodeInput;
    type Output = DecodeResult;

    /// Decodes the answer for the frame over its feature maps; `cancelled` is polled between
    /// tokens. A slow decoder with `[decoder] slow_samples` above 1 writes that many S-CoTs
    /// from one prefill and answers with the voted one ([`vote`]).
    fn work(&mut self, i: DecodeInput, mut cancelled: Cancelled) -> Result<DecodeResult, PipelineError> {
        i.features.check_finite()?;
        let (frame, grid) = (&i.frame, i.features.grid);
        let image_tokens = grid.iter().product::<usize>() / self.image_tokens_per_merge;
        let prompt = self.template.render(&frame.ego, frame.command.name(), image_tokens);
        let ids = self.tokenizer.encode(&prompt)?;
        let first = self.text.prefill_last(&ids, Some((&i.features.vision, &[grid])))?;
        let mut answers = Vec::with_capacity(self.samples.count);
        for k in 0..self.samples.count {
            if k > 0 {
                // The next answer starts from the same prompt: its prefill is kept.
                self.text.truncate(ids.len())?;
            }
            let opts = self.samples.options(&self.opts, k);
            let answer = self.answer(first.clone(), &opts, &mut cancelled)?;
            let stop = answer.cancelled;
            answers.push(answer);
            if stop {
                break;
            }
        }
        Ok(vote(answers))
    }

    /// The junk replaces the answer; no time is spent decoding it.
    fn garbage(&self) -> Option<DecodeResult> {
        Some(DecodeResult { text: GARBAGE_TEXT.to_string(), tokens: 0, cancelled: false })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FACTS: &str = "environment: weather=clear; lighting=day; visibility=good; signal=none; zone=none\n\
        critical_objects: none\nlanes: left=none; current=free; right=none; route=keep";

    fn scot(intention: &str, action: &str) -> DecodeResult {
        let text = format!("{FACTS}\nintention: {intention}\nreasoning: r.\naction: {action}");
        assert!(parse_output(&text).is_ok(), "{text}");
        DecodeResult { text, tokens: 10, cancelled: false }
    }

    const KEEP: &str = "lateral=straight; longitudinal=keep";
    const SLOW: &str = "lateral=straight; longitudinal=decelerate";

    #[test]
    fn the_vote_takes_the_most_common_action_and_the_earliest_text_with_it() {
        let answers = vec![
            scot("keep_lane, keep_speed", KEEP),
            scot("keep_lane, decelerate", SLOW),
            scot("keep_lane, yield", SLOW),
        ];
        let second = answers[1].text.clone();
        let v = vote(answers);
        assert_eq!((v.text, v.tokens, v.cancelled), (second, 30, false));
    }

    #[test]
    fn a_tie_goes_to_the_earliest_answer_so_one_sample_is_the_greedy_decoder() {
        let first = scot("keep_lane, keep_speed", KEEP);
        let v = vote(vec![first.clone(), scot("keep_lane, decelerate", SLOW)]);
        assert_eq!(v.text, first.text);
        assert_eq!(vote(vec![first.clone()]), first);
    }

    #[test]
    fn answers_that_do_not_parse_or_were_cancelled_do_not_vote() {
        let junk = DecodeResult { text: "environment: weather=".into(), tokens: 4, cancelled: false };
        let cut = DecodeResult { cancelled: true, ..scot("keep_lane, keep_speed", KEEP) };
        let good = scot("keep_lane, decelerate", SLOW);
        let v = vote(vec![junk.clone(), junk.clone(), cut.clone(), good.clone()]);
        assert_eq!((v.text, v.tokens, v.cancelled), (good.text, 28, false));
        // Nothing parses: the first answer stands, for the validation gate to judge.
        assert_eq!(vote(vec![junk.clone(), junk.clone()]).text, junk.text);
        // Nothing finished: the frame was cancelled.
        let v = vote(vec![cut.clone()]);
        assert!(v.cancelled, "{v:?}");
    }

    #[test]
    fn the_first_sample_is_greedy_and_the_others_are_seeded_apart() {
        let s = Samples { count: 3, temperature: 0.7, top_p: 0.9 };
        let base = GenerateOptions { max_new_tokens: 5, seed: 7, ..Default::default() };
        assert_eq!(s.options(&base, 0), base);
        let (a, b) = (s.options(&base, 1), s.options(&base, 2));
        assert_eq!((a.temperature, a.top_p, a.max_new_tokens), (0.7, 0.9, 5));
        assert_ne!(a.seed, b.seed);
        assert_eq!(a, s.options(&base, 1), "the same sample, the same options");
    }
}
