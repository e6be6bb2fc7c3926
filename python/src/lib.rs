//! `dualpath_rewards._native`: the Rust side of the Python module.
//!
//! It only moves text in and out: every reward is computed by
//! `dualpath_rewards::score`, the same function `dualpath reward` calls, and a
//! score crosses as the exact JSON line the command writes. The Python package
//! (`dualpath_rewards/__init__.py`) turns completions into text and exposes
//! the TRL reward functions. [`scot`] gives Python the runtime's prompt rendering,
//! parser, action line and vocabularies.

use std::collections::HashMap;
use std::path::PathBuf;

use dualpath_rewards::{
    parse_mode, score, ConfigError, LabelSet, RewardConfig, RewardLabel, Score, ScoredLine,
};
use dualpath_scot::DecodePath;
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;

mod scot;

fn config_error(e: ConfigError) -> PyErr {
    match e {
        ConfigError::Read { .. } => PyOSError::new_err(e.to_string()),
        _ => PyValueError::new_err(e.to_string()),
    }
}

/// One completion to score: its text, its label (JSON text or an id) and mode.
struct Item {
    text: String,
    label: Option<String>,
    id: Option<String>,
    mode: Option<String>,
}

/// A scored completion: its id, and its score.
type Scored = (String, Score);

/// The scorer: a configuration and, optionally, a labels file to look ids up in.
#[pyclass(frozen, module = "dualpath_rewards._native")]
struct Scorer {
    config: RewardConfig,
    labels: Option<(LabelSet, String)>,
}

impl Scorer {
    /// Scores every item; the first bad one is the error, named by its index.
    fn score_items(&self, items: &[Item]) -> Result<Vec<Scored>, String> {
        // A GRPO batch repeats each label G times: decode each distinct text once.
        let mut decoded: HashMap<&str, RewardLabel> = HashMap::new();
        let mut out = Vec::with_capacity(items.len());
        for (i, item) in items.iter().enumerate() {
            let at = |reason: String| format!("completion {i}: {reason}");
            let mode: Option<DecodePath> = item.mode.as_deref().map(parse_mode).transpose().map_err(at)?;
            let label: &RewardLabel = match (&item.label, &item.id) {
                (Some(text), _) => {
                    if !decoded.contains_key(text.as_str()) {
                        let label = RewardLabel::from_json(text).map_err(|e| at(format!("label: {e}")))?;
                        decoded.insert(text, label);
                    }
                    &decoded[text.as_str()]
                }
                (None, Some(id)) => match &self.labels {
                    Some((set, path)) => set.get(id).map_err(|e| at(format!("{e} in {path}")))?,
                    None => {
                        return Err(at(format!(
                            "id `{id}` but no labels file: give the label, or labels_path to the scorer"
                        )))
                    }
                },
                (None, None) => return Err(at("neither a label nor an id".into())),
            };
            out.push((label.label.id.clone(), score(&self.config, label, &item.text, mode)));
        }
        Ok(out)
    }

    fn score_detached(&self, py: Python<'_>, items: Vec<Item>) -> PyResult<Vec<Scored>> {
        py.detach(|| self.score_items(&items)).map_err(PyValueError::new_err)
    }
}

/// Zips the per-completion columns, checking that every given one has one entry per text.
fn items(
    texts: Vec<String>,
    labels: Option<Vec<Option<String>>>,
    ids: Option<Vec<Option<String>>>,
    modes: Option<Vec<Option<String>>>,
) -> PyResult<Vec<Item>> {
    let n = texts.len();
    for (name, column) in [("labels", &labels), ("ids", &ids), ("modes", &modes)] {
        if let Some(c) = column {
            if c.len() != n {
                return Err(PyValueError::new_err(format!(
                    "{name} has {} entries for {n} completions",
                    c.len()
                )));
            }
        }
    }
    let column = |c: Option<Vec<Option<String>>>| c.unwrap_or_else(|| vec![None; n]);
    Ok(texts
        .into_iter()
        .zip(column(labels))
        .zip(column(ids))
        .zip(column(modes))
        .map(|(((text, label), id), mode)| Item { text, label, id, mode })
        .collect())
}

#[pymethods]
impl Scorer {
    /// `Scorer(config_path=None, labels_path=None)`: the shipped configs/rewards.toml
    /// unless `config_path` is given; `labels_path`, a labels file (scot.md section
    /// 6) to look completion ids up in. A bad labels line is an error.
    #[new]
    #[pyo3(signature = (config_path=None, labels_path=None))]
    fn new(config_path: Option<PathBuf>, labels_path: Option<PathBuf>) -> PyResult<Self> {
        let config = match config_path {
            Some(path) => RewardConfig::load(&path).map_err(config_error)?,
            None => RewardConfig::default(),
        };
        let labels = match labels_path {
            None => None,
            Some(path) => {
                let name = path.display().to_string();
                let text = std::fs::read_to_string(&path)
                    .map_err(|e| PyOSError::new_err(format!("cannot read {name}: {e}")))?;
                let set = LabelSet::from_text(&text);
                if !set.skipped().is_empty() {
                    let lines: Vec<String> =
                        set.skipped().iter().map(|s| format!("{name}:{}: {}", s.line, s.reason)).collect();
                    return Err(PyValueError::new_err(format!("bad labels: {}", lines.join("; "))));
                }
                Some((set, name))
            }
        };
        Ok(Scorer { config, labels })
    }

    /// `(1.0, w_logic, w_risk)`: the weights of `R_base`, `R_logic`, `R_risk` in the total.
    #[getter]
    fn weights(&self) -> (f64, f64, f64) {
        (1.0, self.config.weights.logic, self.config.weights.risk)
    }

    /// The number of labels of the labels file (0 without one).
    #[getter]
    fn label_count(&self) -> usize {
        self.labels.as_ref().map_or(0, |(set, _)| set.len())
    }

    /// Scores completion texts; each has a label (JSON text) or an id in the
    /// labels file, and an optional mode. Returns one JSON line each, exactly
    /// as `dualpath reward` writes it. Runs without the GIL.
    #[pyo3(signature = (texts, labels=None, ids=None, modes=None))]
    fn score_json(
        &self,
        py: Python<'_>,
        texts: Vec<String>,
        labels: Option<Vec<Option<String>>>,
        ids: Option<Vec<Option<String>>>,
        modes: Option<Vec<Option<String>>>,
    ) -> PyResult<Vec<String>> {
        let scored = self.score_detached(py, items(texts, labels, ids, modes)?)?;
        Ok(scored.iter().map(|(id, s)| ScoredLine { id, score: s }.to_json()).collect())
    }

    /// Like `score_json`, but returns `(R_base, w_logic R_logic, w_risk R_risk, total)`
    /// per completion (the three add up to the total). Runs without the GIL.
    #[pyo3(signature = (texts, labels=None, ids=None, modes=None))]
    fn weighted_terms(
        &self,
        py: Python<'_>,
        texts: Vec<String>,
        labels: Option<Vec<Option<String>>>,
        ids: Option<Vec<Option<String>>>,
        modes: Option<Vec<Option<String>>>,
    ) -> PyResult<Vec<(f64, f64, f64, f64)>> {
        let scored = self.score_detached(py, items(texts, labels, ids, modes)?)?;
        Ok(scored
            .iter()
            .map(|(_, s)| {
                let [b, l, r] = s.weighted(&self.config);
                (b, l, r, s.total)
            })
            .collect())
    }
}

/// The native module.
#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Scorer>()?;
    m.add("DEFAULT_CONFIG_TOML", dualpath_rewards::DEFAULT_CONFIG_TOML)?;
    scot::register(m)?;
    Ok(())
}
