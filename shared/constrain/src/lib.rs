//! Constrained decoding for the dualpath decoders.
//!
//! A decoder asks an [`OutputConstraint`] which tokens may come next and samples only
//! among them, so its answer always parses:
//! - the fast decoder is held to the one action line;
//! - the slow decoder is held to the six-line S-CoT, and with the rules on, once its
//!   three fact lines are written, to an intention and an action that pass all nine
//!   rules of the contract for those facts.
//!
//! The grammars are the scot crate's ([`dualpath_scot::grammar`]), generated from its
//! vocabularies; this crate turns them into token masks with `llguidance` (an Earley
//! parser over a token trie, as vLLM and llama.cpp use) over the checkpoint's own
//! `tokenizer.json`. [`Grammars::new`] compiles both grammars once, so a tokenizer or
//! grammar that cannot be used fails when the decoder starts, not on a frame.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use dualpath_scot::grammar::{self, FACT_LINES};
use dualpath_scot::{parse_scot, DecodePath};
use llguidance::api::TopLevelGrammar;
use llguidance::toktrie::{TokEnv, TokRxInfo, TokTrie, TokenId, TokenizerEnv};
use llguidance::{Matcher, ParserFactory};

/// Why a constraint could not be built or advanced; each names the part.
#[derive(Debug, thiserror::Error)]
pub enum ConstrainError {
    /// The `tokenizer.json` cannot be turned into token byte strings.
    #[error("tokenizer.json: {0}")]
    Tokenizer(String),
    /// A grammar does not compile over this tokenizer.
    #[error("the {which} grammar does not compile: {reason}")]
    Grammar {
        /// `fast`, `slow` or `rule-safe slow`.
        which: &'static str,
        /// What llguidance said.
        reason: String,
    },
    /// The decoder produced a token the constraint did not allow, or the parser failed.
    #[error("constrained decoding: {0}")]
    Step(String),
}

/// The token trie of one tokenizer; `tokenize_bytes` is only used by llguidance for
/// forced text, where the trie's greedy split is exact enough.
struct Vocabulary {
    trie: TokTrie,
}

impl TokenizerEnv for Vocabulary {
    fn tok_trie(&self) -> &TokTrie {
        &self.trie
    }
    fn tokenize_bytes(&self, s: &[u8]) -> Vec<TokenId> {
        self.trie.greedy_tokenize(s)
    }
}

/// Byte strings of every token of a Hugging Face `tokenizer.json`, padded with empty
/// (never allowed) entries to `model_vocab`. Byte-level BPE (Qwen's) and byte-fallback
/// models are read by llguidance; a Unigram vocabulary (a list of `[piece, score]`
/// pairs, as the project tokenizer has) is first given ids by position.
fn token_bytes(
    tokenizer_json: &serde_json::Value,
    model_vocab: usize,
) -> Result<Vec<Vec<u8>>, ConstrainError> {
    let mut json = tokenizer_json.clone();
    if let Some(pieces) = json["model"]["vocab"].as_array() {
        let map: serde_json::Map<String, serde_json::Value> = pieces
            .iter()
            .enumerate()
            .map(|(id, p)| {
                p.get(0).and_then(|s| s.as_str()).map(|s| (s.to_string(), id.into())).ok_or_else(|| {
                    ConstrainError::Tokenizer(format!("model.vocab[{id}] is not a [piece, score] pair"))
                })
            })
            .collect::<Result<_, _>>()?;
        json["model"]["vocab"] = serde_json::Value::Object(map);
    }
    let mut bytes = llguidance::token_bytes_from_tokenizer_json(&json)
        .map_err(|e| ConstrainError::Tokenizer(e.to_string()))?;
    one_token_per_byte_string(&mut bytes, &json["model"]["vocab"]);
    if bytes.len() > model_vocab {
        return Err(ConstrainError::Tokenizer(format!(
            "{} tokens, more than the model's vocabulary of {model_vocab}",
            bytes.len()
        )));
    }
    bytes.resize(model_vocab, Vec::new());
    Ok(bytes)
}

/// Leaves one token per byte string: the token trie offers only one id for a string
/// two tokens share, and it must be the one the tokenizer itself produces, which the
/// model was trained on. A byte-fallback piece (`<0x3A>`) gives way to the piece that
/// spells the same bytes (`:`), which the tokenizer always prefers; among other
/// duplicates the lowest id stays. The others get no bytes: never allowed.
fn one_token_per_byte_string(bytes: &mut [Vec<u8>], vocab: &serde_json::Value) {
    let mut is_byte_piece = vec![false; bytes.len()];
    if let Some(map) = vocab.as_object() {
        for (piece, id) in map {
            let is_byte = piece.len() == 6 && piece.starts_with("<0x") && piece.ends_with('>');
            if let Some(slot) = id.as_u64().and_then(|id| is_byte_piece.get_mut(id as usize)) {
                *slot = is_byte;
            }
        }
    }
    let mut keeper: HashMap<Vec<u8>, usize> = HashMap::new();
    for id in 0..bytes.len() {
        if bytes[id].is_empty() {
            continue;
        }
        match keeper.get(&bytes[id]).copied() {
            None => {
                keeper.insert(bytes[id].clone(), id);
            }
            Some(kept) if is_byte_piece[kept] && !is_byte_piece[id] => {
                bytes[kept].clear();
                keeper.insert(bytes[id].clone(), id);
            }
            Some(_) => bytes[id].clear(),
        }
    }
}

/// Most rule-safe grammars kept compiled. Which actions pass with which intention takes
/// few distinct shapes (about a hundred), so the cache stays warm; past the limit a
/// grammar is compiled for its answer alone.
const RULE_SAFE_CACHE: usize = 512;

/// The compiled grammars of one decoder over its tokenizer. Cheap to clone: clones share
/// the compiled grammars and the lexer caches that keep masks fast.
#[derive(Clone)]
pub struct Grammars(Arc<Compiled>);

struct Compiled {
    factory: ParserFactory,
    /// Fresh matchers of the fast and slow grammars; an answer starts from a clone, which
    /// shares the lexer's state cache (warm after the first answers) and not the parse.
    fast: Matcher,
    slow: Matcher,
    /// Rule-safe rests by grammar text.
    rule_safe: Mutex<HashMap<String, Matcher>>,
    end_token: TokenId,
}

impl std::fmt::Debug for Grammars {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Grammars").field("end_token", &self.0.end_token).finish_non_exhaustive()
    }
}

impl Grammars {
    /// Builds the token trie of `tokenizer_json` for a model with `model_vocab` logits,
    /// ending answers with `end_token` (`<|im_end|>`), and compiles the fast and slow
    /// grammars.
    pub fn new(
        tokenizer_json: &serde_json::Value,
        model_vocab: usize,
        end_token: u32,
    ) -> Result<Self, ConstrainError> {
        let words = token_bytes(tokenizer_json, model_vocab)?;
        if words.get(end_token as usize).is_none_or(|w| w.is_empty()) {
            return Err(ConstrainError::Tokenizer(format!("the end token {end_token} has no entry")));
        }
        let info = TokRxInfo::new(model_vocab as u32, end_token);
        let env: TokEnv = Arc::new(Vocabulary { trie: TokTrie::from(&info, &words) });
        let mut factory =
            ParserFactory::new_simple(&env).map_err(|e| ConstrainError::Tokenizer(e.to_string()))?;
        factory.quiet();
        let fast = compile(&factory, "fast", grammar::fast_output())?;
        let slow = compile(&factory, "slow", grammar::slow_output())?;
        Ok(Grammars(Arc::new(Compiled { factory, fast, slow, rule_safe: Mutex::default(), end_token })))
    }

    /// A fresh constraint for one answer of `path`; `rules` turns on the rule-safe
    /// intention and action of a slow answer (ignored on the fast path).
    pub fn start(&self, path: DecodePath, rules: bool) -> OutputConstraint {
        let matcher = match path {
            DecodePath::Fast => self.0.fast.clone(),
            DecodePath::Slow => self.0.slow.clone(),
        };
        OutputConstraint {
            grammars: self.clone(),
            matcher,
            rule_safe_matcher: None,
            rules: rules && path == DecodePath::Slow,
            tokens: Vec::new(),
            bytes: Vec::new(),
            rule_safe: RuleSafe::Pending,
        }
    }

    /// A matcher of the rule-safe rest `lark`, compiled once and cloned after.
    fn rule_safe_rest(&self, lark: String) -> Result<Matcher, ConstrainError> {
        let mut cache = self.0.rule_safe.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(m) = cache.get(&lark) {
            return Ok(m.clone());
        }
        let m = compile(&self.0.factory, "rule-safe slow", lark.clone())?;
        if cache.len() < RULE_SAFE_CACHE {
            cache.insert(lark, m.clone());
        }
        Ok(m)
    }
}

fn compile(factory: &ParserFactory, which: &'static str, lark: String) -> Result<Matcher, ConstrainError> {
    let parser = factory
        .create_parser(TopLevelGrammar::from_lark(lark))
        .map_err(|e| ConstrainError::Grammar { which, reason: e.to_string() })?;
    let matcher = Matcher::new(Ok(parser));
    if let Some(reason) = matcher.get_error() {
        return Err(ConstrainError::Grammar { which, reason });
    }
    Ok(matcher)
}

/// A parser step that failed (llguidance reports `anyhow` errors).
fn step_error(e: impl std::fmt::Display) -> ConstrainError {
    ConstrainError::Step(e.to_string())
}

const NO_SAFE_PAIR: &str = "no intention and action pass the rules for these facts";

/// Where the rule-safe part of a slow answer stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RuleSafe {
    /// The fact lines are not written yet (or the rules are off).
    Pending,
    /// The rule-safe grammar took over after the fact lines.
    Active,
    /// It could not take over; the answer stays under the format grammar only, and the
    /// validation gate decides. The reason says why (no passing pair for these facts).
    Declined(String),
}

/// The constraint of one answer being decoded.
pub struct OutputConstraint {
    grammars: Grammars,
    /// The format grammar, for the whole answer.
    matcher: Matcher,
    /// The rule-safe rest once it took over, beside the format grammar: a token is allowed
    /// when both allow it.
    rule_safe_matcher: Option<Matcher>,
    rules: bool,
    tokens: Vec<TokenId>,
    /// The answer's bytes so far (the tokens' bytes from the trie: no detokenizing).
    bytes: Vec<u8>,
    rule_safe: RuleSafe,
}

impl std::fmt::Debug for OutputConstraint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OutputConstraint")
            .field("tokens", &self.tokens.len())
            .field("rule_safe", &self.rule_safe)
            .finish_non_exhaustive()
    }
}

impl OutputConstraint {
    /// Sets every logit the constraint does not allow next to `-inf`; once the answer is
    /// complete only the end token stays. `logits` has one entry per token of the model.
    pub fn mask(&mut self, logits: &mut [f32]) -> Result<(), ConstrainError> {
        let mut allowed = self.matcher.compute_mask_or_eos().map_err(step_error)?;
        if let Some(rules) = self.rule_safe_matcher.as_mut() {
            allowed.and(&rules.compute_mask_or_eos().map_err(step_error)?);
        }
        if allowed.is_zero() {
            return Err(ConstrainError::Step(format!(
                "no token can follow the {} tokens decoded",
                self.tokens.len()
            )));
        }
        if allowed.len() < logits.len() {
            logits[allowed.len()..].fill(f32::NEG_INFINITY);
        }
        let n = logits.len();
        allowed.iter_unset_entries(|id| {
            if id < n {
                logits[id] = f32::NEG_INFINITY;
            }
        });
        Ok(())
    }

    /// Records the sampled `token`.
    pub fn advance(&mut self, token: u32) -> Result<(), ConstrainError> {
        if token == self.grammars.0.end_token {
            return Ok(());
        }
        self.matcher.consume_token(token).map_err(step_error)?;
        if let Some(rules) = self.rule_safe_matcher.as_mut() {
            rules.consume_token(token).map_err(step_error)?;
        }
        self.tokens.push(token);
        if self.rules && self.rule_safe == RuleSafe::Pending {
            let token_bytes = self.grammars.0.factory.tok_env().tok_trie().token(token);
            let newline = token_bytes.contains(&b'\n');
            self.bytes.extend_from_slice(token_bytes);
            let facts_end = || self.bytes.iter().enumerate().filter(|(_, &b)| b == b'\n').nth(FACT_LINES - 1);
            if let Some((end, _)) = facts_end().filter(|_| newline) {
                self.rule_safe = match std::str::from_utf8(&self.bytes[..=end]) {
                    Ok(facts) => {
                        let facts = facts.to_string();
                        let ends_at_facts = end + 1 == self.bytes.len();
                        self.take_over(&facts, ends_at_facts)
                    }
                    Err(_) => RuleSafe::Declined("fact lines are not UTF-8".into()),
                };
                tracing::debug!(state = ?self.rule_safe, "rule-safe decoding");
            }
        }
        Ok(())
    }

    /// Adds the rule-safe rest for the facts in `facts_text` beside the format grammar.
    /// When the tokens end exactly at the fact lines (the usual case: tokenizers split at
    /// line breaks) the cached rule-safe rest starts from there; otherwise a grammar with
    /// the fact lines spelled out is compiled and the answer's tokens replayed into it.
    fn take_over(&mut self, facts_text: &str, ends_at_facts: bool) -> RuleSafe {
        // The fact lines with a placeholder rest parse to the facts (the grammar wrote
        // them, so they parse; anything else is reported, not trusted).
        let placeholder = "intention: keep_lane\nreasoning: -\naction: lateral=straight; longitudinal=keep";
        let facts = match parse_scot(&format!("{facts_text}{placeholder}")) {
            Ok(f) => f,
            Err(e) => return RuleSafe::Declined(format!("fact lines do not parse: {e}")),
        };
        let matcher = if ends_at_facts {
            let Some(lark) = grammar::rule_safe_rest(&facts) else {
                return RuleSafe::Declined(NO_SAFE_PAIR.into());
            };
            match self.grammars.rule_safe_rest(lark) {
                Ok(m) => m,
                Err(e) => return RuleSafe::Declined(e.to_string()),
            }
        } else {
            let Some(lark) = grammar::rule_safe_slow_output(facts_text, &facts) else {
                return RuleSafe::Declined(NO_SAFE_PAIR.into());
            };
            let mut m = match compile(&self.grammars.0.factory, "rule-safe slow", lark) {
                Ok(m) => m,
                Err(e) => return RuleSafe::Declined(e.to_string()),
            };
            if let Err(e) = m.consume_tokens(&self.tokens) {
                return RuleSafe::Declined(format!("decoded tokens do not replay: {e}"));
            }
            m
        };
        self.rule_safe_matcher = Some(matcher);
        RuleSafe::Active
    }

    /// Where the rule-safe part stands.
    pub fn rule_safe(&self) -> &RuleSafe {
        &self.rule_safe
    }
}
