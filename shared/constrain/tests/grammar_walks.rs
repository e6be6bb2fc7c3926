//! Random walks through the token masks: whatever tokens a decoder picks among those
//! allowed, the answer it ends with parses, and with the rules on it passes all nine.

use dualpath_constrain::{ConstrainError, Grammars, RuleSafe};
use dualpath_qwen3vl::tokenizer::{project_tokenizer_json, Tokenizer};
use dualpath_scot::{parse_output, validate, DecodePath, Output};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};

/// The tiny planner's vocabulary (the project tokenizer rounded up to 64).
const MODEL_VOCAB: usize = 640;

struct Walk {
    text: String,
    ended: bool,
    rule_safe: RuleSafe,
}

fn setup() -> (Grammars, Tokenizer, u32) {
    let tok = Tokenizer::project();
    let end = tok.require("<|im_end|>").unwrap();
    (Grammars::new(&project_tokenizer_json(), MODEL_VOCAB, end).unwrap(), tok, end)
}

/// Picks uniformly among the allowed tokens, taking the end token whenever it is
/// allowed with probability `p_end`, until the end token or `max` tokens.
fn walk(g: &Grammars, tok: &Tokenizer, end: u32, path: DecodePath, rules: bool, seed: u64) -> Walk {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut c = g.start(path, rules);
    let mut ids = Vec::new();
    let p_end = 0.7;
    for _ in 0..3000 {
        let mut logits = vec![0f32; MODEL_VOCAB];
        c.mask(&mut logits).unwrap();
        let allowed: Vec<u32> = (0..MODEL_VOCAB as u32).filter(|&i| logits[i as usize].is_finite()).collect();
        assert!(!allowed.is_empty());
        let pick = if allowed.contains(&end) && rng.random_bool(p_end) {
            end
        } else {
            // Prefer short tokens rarely: uniform over all keeps the walk varied.
            allowed[rng.random_range(0..allowed.len())]
        };
        if pick == end {
            let text = tok.decode(&ids, true).unwrap();
            return Walk { text, ended: true, rule_safe: c.rule_safe().clone() };
        }
        ids.push(pick);
        c.advance(pick).unwrap();
    }
    Walk { text: tok.decode(&ids, true).unwrap(), ended: false, rule_safe: c.rule_safe().clone() }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn every_fast_answer_the_grammar_allows_is_one_action_line(seed in any::<u64>()) {
        let (g, tok, end) = setup();
        let w = walk(&g, &tok, end, DecodePath::Fast, false, seed);
        prop_assert!(w.ended, "no end after 3000 tokens: {:?}", w.text);
        prop_assert!(matches!(parse_output(&w.text), Ok(Output::Fast(_))), "{:?}", w.text);
    }

    #[test]
    fn every_slow_answer_the_grammar_allows_parses(seed in any::<u64>()) {
        let (g, tok, end) = setup();
        let w = walk(&g, &tok, end, DecodePath::Slow, false, seed);
        prop_assert!(w.ended, "no end after 3000 tokens: {:?}", w.text);
        let parsed = parse_output(&w.text);
        prop_assert!(matches!(parsed, Ok(Output::Slow(_))), "{:?}: {:?}", w.text, parsed);
        prop_assert_eq!(w.rule_safe, RuleSafe::Pending);
    }

    #[test]
    fn every_rule_safe_answer_passes_all_nine_rules(seed in any::<u64>()) {
        let (g, tok, end) = setup();
        let w = walk(&g, &tok, end, DecodePath::Slow, true, seed);
        prop_assert!(w.ended, "no end after 3000 tokens: {:?}", w.text);
        let Ok(Output::Slow(scot)) = parse_output(&w.text) else {
            return Err(TestCaseError::fail(format!("does not parse: {:?}", w.text)));
        };
        match w.rule_safe {
            RuleSafe::Active => prop_assert!(validate(&scot).is_empty(), "{:?}: {:?}", w.text, validate(&scot).ids()),
            other => prop_assert!(false, "rule-safe part not active: {other:?} for {:?}", w.text),
        }
    }
}

#[test]
fn a_tokenizer_without_a_known_decoder_is_refused() {
    let mut json = project_tokenizer_json();
    json["decoder"] = serde_json::json!({"type": "Metaspace"});
    let err = Grammars::new(&json, MODEL_VOCAB, 0).unwrap_err();
    assert!(matches!(err, ConstrainError::Tokenizer(_)), "{err}");
}

#[test]
fn a_model_vocabulary_smaller_than_the_tokenizer_is_refused() {
    let tok = Tokenizer::project();
    let end = tok.require("<|im_end|>").unwrap();
    let err = Grammars::new(&project_tokenizer_json(), 100, end).unwrap_err();
    assert!(err.to_string().contains("more than the model's vocabulary of 100"), "{err}");
}

#[test]
fn a_token_outside_the_mask_is_an_error() {
    let (g, tok, _) = setup();
    let mut c = g.start(DecodePath::Fast, false);
    let bad = tok.encode("lanes").unwrap()[0];
    let err = c.advance(bad).unwrap_err();
    assert!(matches!(err, ConstrainError::Step(_)), "{err}");
}

/// Feeds `text`'s own tokens (as the tokenizer splits it, which the model is trained on)
/// through a constraint, each checked to be allowed.
fn replay(g: &Grammars, tok: &Tokenizer, path: DecodePath, rules: bool, text: &str) -> RuleSafe {
    let ids = tok.encode(text).unwrap();
    let mut c = g.start(path, rules);
    for (i, &t) in ids.iter().enumerate() {
        let mut logits = vec![0f32; MODEL_VOCAB];
        c.mask(&mut logits).unwrap();
        assert!(
            logits[t as usize].is_finite(),
            "token {t} ({:?}) refused after {:?}",
            tok.decode(&[t], false).unwrap(),
            tok.decode(&ids[..i], false).unwrap()
        );
        c.advance(t).unwrap();
    }
    let mut logits = vec![0f32; MODEL_VOCAB];
    c.mask(&mut logits).unwrap();
    let end = tok.require("<|im_end|>").unwrap();
    assert!(logits[end as usize].is_finite(), "the end is refused after {text:?}");
    c.rule_safe().clone()
}

#[test]
fn the_shipped_labels_own_tokens_are_allowed() {
    let (g, tok, _) = setup();
    let labels =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples/replay/labels.jsonl"))
            .unwrap();
    let (mut slow, mut passing) = (0, 0);
    for line in labels.lines().take(120) {
        let label: serde_json::Value = serde_json::from_str(line).unwrap();
        let action = dualpath_scot::MetaAction {
            lateral: label["action"]["lateral"].as_str().unwrap().parse().unwrap(),
            longitudinal: label["action"]["longitudinal"].as_str().unwrap().parse().unwrap(),
        };
        replay(&g, &tok, DecodePath::Fast, false, &action.to_string());
        let Some(scot) = label["scot"].as_str() else { continue };
        slow += 1;
        assert_eq!(replay(&g, &tok, DecodePath::Slow, false, scot), RuleSafe::Pending);
        if validate(&dualpath_scot::parse_scot(scot).unwrap()).is_empty() {
            passing += 1;
            assert_eq!(replay(&g, &tok, DecodePath::Slow, true, scot), RuleSafe::Active, "{scot}");
        }
    }
    assert!(slow > 20 && passing > 20, "{slow} S-CoT labels, {passing} passing");
}
