//! `dualpath arbiter`: the scene-complexity Arbiter's tools (docs/arbiter.md).
//!
//! - `init --preset tiny|small|mid|qwen3vl-4b|qwen3vl-4b-wide --out DIR [--seed N]` writes a random Arbiter folder.
//! - `score --model DIR --features FILE.safetensors ...` prints P_complex for each features file
//!   (as `dualpath encode` writes them), one JSON line each.
//! - `train --train F --val F --labels L --out DIR` fits it on feature dumps
//!   (`dualpath features dump`) with the risk-weighted loss, C_r computed offline from the fast
//!   decoder's answers recorded in the dump; AdamW, early stopping on the validation loss.
//! - `calibrate --model DIR --features F --labels L --out DIR` sweeps tau, writes the table,
//!   JSON and PNG, and with `--config FILE` writes the chosen tau into the run configuration.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context};
use dualpath_arbiter::calibrate::{choose_tau, render_table, sweep, tau_grid, PathLatency, SweepRow};
use dualpath_arbiter::candle_core::Device;
use dualpath_arbiter::dataset::{read_dump, DumpedFrame};
use dualpath_arbiter::risk::{risk_cost, RiskCost, RiskWeights};
use dualpath_arbiter::train::{train, Example, TrainConfig};
use dualpath_arbiter::{Arbiter, ArbiterConfig, FeatureMaps};
use dualpath_scot::{Label, LineOutcome, RecordDecoder};

use super::{for_each_line, open_input, InputLine};

/// Arguments of `dualpath arbiter`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to do.
    #[command(subcommand)]
    pub action: Action,
}

/// `dualpath arbiter` actions.
#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Write a randomly initialised Arbiter (config.json + model.safetensors).
    #[command(after_help = "Example:\n  dualpath arbiter init --preset tiny --out arbiter/")]
    Init {
        /// tiny (reads the tiny Qwen3-VL's 64-wide features), small (the small Qwen3-VL's
        /// 128-wide ones), mid (the mid benchmark preset's 512-wide ones), qwen3vl-2b (Qwen3-VL-2B's 2048-wide maps projected to 256),
        /// qwen3vl-4b (2560-wide maps projected to 256; 2.8 M parameters) or qwen3vl-4b-wide
        /// (the paper's d_model 2560).
        #[arg(long)]
        preset: String,
        /// Output folder (created).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the random weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Score feature files: prints {"features": FILE, "p_complex": P, "tokens": [..]} per file.
    #[command(
        after_help = "Example:\n  dualpath arbiter score --model arbiter/ --features f1.safetensors --features f2.safetensors"
    )]
    Score {
        /// Arbiter folder (config.json + model.safetensors).
        #[arg(long)]
        model: PathBuf,
        /// Features files holding the maps named in the config's `feature_names`
        /// (by default `embeds`, `deepstack_0..2`); repeat to score several frames in one batch.
        #[arg(long, required = true)]
        features: Vec<PathBuf>,
    },
    /// Train on feature dumps with L = BCE + w_r * mean(y * C_r * -log P_complex).
    #[command(
        after_help = "Example:\n  dualpath arbiter train --train feats/train --val feats/val --labels ann/labels.jsonl \\\n      --init arbiter-init/ --out models/tiny-arbiter"
    )]
    Train(TrainArgs),
    /// Sweep tau on a split: FNR, routing F1, precision, recall, slow share and expected
    /// latency per tau (sweep.md, sweep.json, sweep.png); choose tau by the stated rule.
    #[command(
        after_help = "Examples:\n  dualpath arbiter calibrate --model models/tiny-arbiter --features feats/val --labels ann/labels.jsonl \\\n      --summary out/run/summary.json --config configs/default.toml --out calib/val\n  dualpath arbiter calibrate --model models/tiny-arbiter --features feats/test --labels ann/labels.jsonl --tau 0.7 --out calib/test"
    )]
    Calibrate(CalibrateArgs),
}

/// Arguments of `dualpath arbiter train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Feature dump of the training split (`dualpath features dump`).
    #[arg(long)]
    pub train: PathBuf,
    /// Feature dump of the validation split (early stopping).
    #[arg(long)]
    pub val: PathBuf,
    /// Labels (scot.md section 6) covering every frame of both dumps; a bad line is an error.
    #[arg(long)]
    pub labels: PathBuf,
    /// Start from this Arbiter folder (e.g. from `arbiter init`); else `--preset` + `--seed`.
    #[arg(long, conflicts_with = "preset")]
    pub init: Option<PathBuf>,
    /// Start from a random Arbiter of this preset.
    #[arg(long)]
    pub preset: Option<String>,
    /// Seed of the random init (`--preset`) and of the shuffling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output Arbiter folder: config.json, model.safetensors, train_report.json.
    #[arg(long)]
    pub out: PathBuf,
    /// C_r weight of a fast action that differs from the reference (paper: 1).
    #[arg(long, default_value_t = 1.0)]
    pub alpha: f64,
    /// C_r weight of a fast action that breaks a scene rule of the reference S-CoT (paper: 1).
    #[arg(long, default_value_t = 1.0)]
    pub gamma: f64,
    /// w_r, weight of the risk term (0: plain BCE).
    #[arg(long, default_value_t = 1.0)]
    pub w_r: f64,
    /// AdamW learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 0.01)]
    pub weight_decay: f64,
    /// Frames per step.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Most epochs.
    #[arg(long, default_value_t = 30)]
    pub epochs: usize,
    /// Stop after this many epochs without a lower validation loss.
    #[arg(long, default_value_t = 5)]
    pub patience: usize,
    /// Stop after this many optimiser steps (smoke runs).
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Also write every training frame's C_r and its parts to this JSON-lines file.
    #[arg(long)]
    pub risk_out: Option<PathBuf>,
}

/// Arguments of `dualpath arbiter calibrate`.
#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// Arbiter folder.
    #[arg(long)]
    pub model: PathBuf,
    /// Feature dump of the split to sweep on (the validation split to choose tau).
    #[arg(long)]
    pub features: PathBuf,
    /// Labels covering every frame of the dump.
    #[arg(long)]
    pub labels: PathBuf,
    /// Output folder: sweep.md, sweep.json, sweep.png.
    #[arg(long)]
    pub out: PathBuf,
    /// The rule's bound: tau is the one with the highest routing F1 among those with FNR at
    /// most this (ties to the larger tau).
    #[arg(long, default_value_t = 0.05)]
    pub max_fnr: f64,
    /// Step of the tau grid 0, step, ..., 1.
    #[arg(long, default_value_t = 0.01)]
    pub step: f64,
    /// Report at this tau instead of choosing one (e.g. a test split at the tau chosen on val);
    /// nothing is written into a config.
    #[arg(long, conflicts_with = "config")]
    pub tau: Option<f64>,
    /// Mean fast- and slow-path latencies from a `dualpath run` summary.json (its
    /// `eval.latency_ms.fast.mean` / `.slow.mean`; the run needs labels).
    #[arg(long, conflicts_with_all = ["fast_ms", "slow_ms"])]
    pub summary: Option<PathBuf>,
    /// Mean latency of a fast-path frame, ms (with --slow-ms).
    #[arg(long, requires = "slow_ms")]
    pub fast_ms: Option<f64>,
    /// Mean latency of a slow-path frame, ms (with --fast-ms).
    #[arg(long, requires = "fast_ms")]
    pub slow_ms: Option<f64>,
    /// Write the chosen tau into this run configuration's `[gates] tau` (the rest of the file
    /// is kept as it is).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let device = Device::Cpu;
    match args.action {
        Action::Init { preset, out, seed } => {
            let cfg = ArbiterConfig::preset(&preset)?;
            let arbiter = Arbiter::init(cfg, seed, &device)?;
            arbiter.save(&out)?;
            let c = arbiter.config();
            eprintln!(
                "arbiter init: {preset} (K {}, depth {}, d_model {}, M {} x {}; {} parameters) -> {}",
                c.num_queries,
                c.depth,
                c.d_model,
                c.num_levels,
                c.feature_dim,
                arbiter.num_parameters(),
                out.display()
            );
        }
        Action::Score { model, features } => {
            let arbiter = load_arbiter(&model, &device)?;
            let names = &arbiter.config().feature_names;
            let frames = features
                .iter()
                .map(|p| FeatureMaps::from_safetensors(p, names, &device))
                .collect::<Result<Vec<_>, _>>()?;
            let scores = arbiter.score_batch(&frames)?;
            for ((path, frame), p) in features.iter().zip(&frames).zip(scores) {
                let line = serde_json::json!({
                    "features": path.display().to_string(),
                    "p_complex": p,
                    "tokens": frame.tokens_per_level(),
                });
                println!("{line}");
            }
        }
        Action::Train(a) => run_train(a, &device)?,
        Action::Calibrate(a) => run_calibrate(a, &device)?,
    }
    Ok(ExitCode::SUCCESS)
}

fn load_arbiter(dir: &Path, device: &Device) -> anyhow::Result<Arbiter> {
    Arbiter::load(dir, device).with_context(|| format!("cannot load Arbiter from {}", dir.display()))
}

/// Reads a labels file; any line that is not a usable label (scot.md section 6, e.g. a
/// complex label without `scot`) is an error naming the file and line: a training set
/// with silently dropped frames would be another training set.
fn read_labels(path: &Path) -> anyhow::Result<HashMap<String, Label>> {
    let mut decoder = RecordDecoder::new();
    let mut labels = HashMap::new();
    let mut first_bad: Option<String> = None;
    let name = path.display().to_string();
    for_each_line(open_input(path)?, &name, |line| {
        let outcome = match line {
            InputLine::Text(t) => decoder.label(&t),
            InputLine::NotUtf8 => LineOutcome::Skipped(decoder.undecodable("not UTF-8")),
        };
        match outcome {
            LineOutcome::Blank => {}
            LineOutcome::Record(l) => {
                labels.insert(l.id.clone(), l);
            }
            LineOutcome::Skipped(s) => {
                if first_bad.is_none() {
                    first_bad = Some(format!("{name} line {}: {}", s.line, s.reason));
                }
            }
        }
    })?;
    if let Some(msg) = first_bad {
        bail!("{msg}");
    }
    Ok(labels)
}

/// The dump's frames with their labels, in dump order; a frame without a label is an error.
fn join_labels<'a>(
    dump: &Path,
    frames: Vec<DumpedFrame>,
    labels: &'a HashMap<String, Label>,
    labels_path: &Path,
) -> anyhow::Result<Vec<(DumpedFrame, &'a Label)>> {
    frames
        .into_iter()
        .map(|f| {
            let label = labels.get(&f.id).with_context(|| {
                format!("frame `{}` of {} has no label in {}", f.id, dump.display(), labels_path.display())
            })?;
            Ok((f, label))
        })
        .collect()
}

fn examples(
    joined: Vec<(DumpedFrame, &Label)>,
    weights: RiskWeights,
) -> anyhow::Result<(Vec<Example>, Vec<RiskCost>)> {
    let mut out = Vec::with_capacity(joined.len());
    let mut costs = Vec::with_capacity(joined.len());
    for (frame, label) in joined {
        let cost = risk_cost(label, &frame.fast_output, weights)?;
        out.push(Example {
            id: frame.id,
            features: frame.features,
            complex: label.complex,
            risk_cost: cost.c_r,
        });
        costs.push(cost);
    }
    Ok((out, costs))
}

/// Counts of C_r values and of the violated rules over the complex frames.
fn risk_summary(costs: &[RiskCost], examples: &[Example]) -> serde_json::Value {
    let mut by_value: std::collections::BTreeMap<String, usize> = Default::default();
    let mut by_rule: std::collections::BTreeMap<String, usize> = Default::default();
    let (mut complex, mut disagree, mut violate, mut sum) = (0usize, 0usize, 0usize, 0.0);
    for (c, e) in costs.iter().zip(examples) {
        if !e.complex {
            continue;
        }
        complex += 1;
        disagree += usize::from(c.disagrees);
        violate += usize::from(c.violates);
        sum += c.c_r;
        *by_value.entry(format!("{}", c.c_r)).or_default() += 1;
        for v in &c.violations {
            *by_rule.entry(v.clone()).or_default() += 1;
        }
    }
    serde_json::json!({
        "complex_frames": complex,
        "fast_disagrees": disagree,
        "fast_violates": violate,
        "mean_c_r": if complex > 0 { sum / complex as f64 } else { 0.0 },
        "c_r_counts": by_value,
        "violations": by_rule,
    })
}

fn run_train(a: TrainArgs, device: &Device) -> anyhow::Result<()> {
    let weights = RiskWeights { alpha: a.alpha, gamma: a.gamma };
    if !(a.alpha.is_finite() && a.alpha >= 0.0 && a.gamma.is_finite() && a.gamma >= 0.0) {
        bail!("--alpha ({}) and --gamma ({}) must be non-negative", a.alpha, a.gamma);
    }
    let arbiter = match (&a.init, &a.preset) {
        (Some(dir), _) => load_arbiter(dir, device)?,
        (None, Some(p)) => Arbiter::init(ArbiterConfig::preset(p)?, a.seed, device)?,
        (None, None) => bail!("give --init DIR or --preset NAME"),
    };
    let cfg = arbiter.config().clone();
    let labels = read_labels(&a.labels)?;
    let load = |dir: &Path| -> anyhow::Result<Vec<(DumpedFrame, &Label)>> {
        let frames = read_dump(dir, &cfg, device)?;
        join_labels(dir, frames, &labels, &a.labels)
    };
    let (train_set, train_costs) = examples(load(&a.train)?, weights)?;
    let (val_set, _) = examples(load(&a.val)?, weights)?;
    let risk = risk_summary(&train_costs, &train_set);
    eprintln!(
        "arbiter train: {} training frames ({} complex), {} validation frames; C_r on complex training frames: {risk}",
        train_set.len(),
        train_set.iter().filter(|e| e.complex).count(),
        val_set.len()
    );
    if let Some(path) = &a.risk_out {
        let mut f = std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
        );
        for c in &train_costs {
            writeln!(f, "{}", serde_json::to_string(c)?)?;
        }
        f.flush()?;
    }
    let tc = TrainConfig {
        lr: a.lr,
        weight_decay: a.weight_decay,
        batch_size: a.batch,
        max_epochs: a.epochs,
        patience: a.patience,
        risk_weight: a.w_r,
        seed: a.seed,
        max_steps: a.max_steps,
    };
    let report = train(&arbiter, &train_set, &val_set, &tc, &mut |e| {
        eprintln!(
            "arbiter train: epoch {:>3} steps {:>5} train loss {:.4} val loss {:.4} (bce {:.4}, risk {:.4}){} {:.1} s",
            e.epoch,
            e.steps,
            e.train_loss,
            e.val.total,
            e.val.bce,
            e.val.risk,
            if e.best { " *" } else { "" },
            e.seconds
        );
    })?;
    arbiter.save(&a.out)?;
    let summary = serde_json::json!({
        "train": a.train.display().to_string(),
        "val": a.val.display().to_string(),
        "labels": a.labels.display().to_string(),
        "init": a.init.as_ref().map(|p| p.display().to_string()),
        "preset": a.preset,
        "parameters": arbiter.num_parameters(),
        "risk_weights": weights,
        "train_config": tc,
        "train_frames": train_set.len(),
        "val_frames": val_set.len(),
        "risk_cost": risk,
        "report": report,
    });
    let path = a.out.join("train_report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    eprintln!(
        "arbiter train: best epoch {} (val loss {:.4}), stopped by {} -> {}",
        report.best_epoch,
        report.best_val.total,
        report.stopped_by,
        a.out.display()
    );
    Ok(())
}

fn latency_from_summary(path: &Path) -> anyhow::Result<PathLatency> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    let mean = |group: &str| {
        v.pointer(&format!("/eval/latency_ms/{group}/mean")).and_then(serde_json::Value::as_f64).with_context(|| {
            format!(
                "{}: no eval.latency_ms.{group}.mean (run `dualpath run` on a folder with labels.jsonl, with frames on both paths)",
                path.display()
            )
        })
    };
    Ok(PathLatency { fast_ms: mean("fast")?, slow_ms: mean("slow")? })
}

fn run_calibrate(a: CalibrateArgs, device: &Device) -> anyhow::Result<()> {
    let arbiter = load_arbiter(&a.model, device)?;
    let labels = read_labels(&a.labels)?;
    let frames = read_dump(&a.features, arbiter.config(), device)?;
    let joined = join_labels(&a.features, frames, &labels, &a.labels)?;
    let latency = match (&a.summary, a.fast_ms, a.slow_ms) {
        (Some(p), _, _) => Some(latency_from_summary(p)?),
        (None, Some(fast_ms), Some(slow_ms)) => {
            if !(fast_ms.is_finite() && fast_ms >= 0.0 && slow_ms.is_finite() && slow_ms >= 0.0) {
                bail!("--fast-ms ({fast_ms}) and --slow-ms ({slow_ms}) must be non-negative");
            }
            Some(PathLatency { fast_ms, slow_ms })
        }
        _ => None,
    };
    let mut scores = Vec::with_capacity(joined.len());
    for chunk in joined.chunks(64) {
        let maps: Vec<FeatureMaps> = chunk.iter().map(|(f, _)| f.features.clone()).collect();
        scores.extend(arbiter.score_batch(&maps)?.into_iter().map(f64::from));
    }
    let split_labels: Vec<Label> = joined.iter().map(|(_, l)| (*l).clone()).collect();
    let mut taus = tau_grid(a.step)?;
    if let Some(t) = a.tau {
        if !(0.0..=1.0).contains(&t) {
            bail!("--tau {t} is outside [0, 1]");
        }
        if !taus.iter().any(|x| (x - t).abs() < 1e-9) {
            taus.push(t);
            taus.sort_by(f64::total_cmp);
        }
    }
    let rows = sweep(&split_labels, &scores, &taus, latency)?;
    let (chosen, rule): (SweepRow, String) = match a.tau {
        Some(t) => (
            rows.iter().find(|r| (r.tau - t).abs() < 1e-9).cloned().expect("tau is in the grid"),
            format!("given: tau = {t}"),
        ),
        None => (
            choose_tau(&rows, a.max_fnr)?.clone(),
            format!(
                "highest routing F1 among the taus with FNR <= {} on this split, ties to the larger tau",
                a.max_fnr
            ),
        ),
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let complex = split_labels.iter().filter(|l| l.complex).count();
    let table = render_table(&rows, Some(chosen.tau));
    let header = format!(
        "Tau sweep of {} on {} ({} frames, {} complex); rule: {rule}.{}\n\n",
        a.model.display(),
        a.features.display(),
        split_labels.len(),
        complex,
        latency.map_or_else(
            || " No latencies given: expected latency not computed.".to_string(),
            |l| format!(" Expected latency from fast {:.1} ms, slow {:.1} ms.", l.fast_ms, l.slow_ms)
        )
    );
    std::fs::write(a.out.join("sweep.md"), header + &table)?;
    let json = serde_json::json!({
        "model": a.model.display().to_string(),
        "features": a.features.display().to_string(),
        "frames": split_labels.len(),
        "complex": complex,
        "rule": rule,
        "max_fnr": a.max_fnr,
        "latency": latency,
        "chosen": chosen,
        "sweep": rows,
    });
    std::fs::write(a.out.join("sweep.json"), serde_json::to_string_pretty(&json)? + "\n")?;
    let title = format!("TAU SWEEP: {} FRAMES, {} COMPLEX", split_labels.len(), complex);
    dualpath_arbiter::plot::plot_sweep(&a.out.join("sweep.png"), &rows, Some(chosen.tau), &title)?;
    print!("{table}");
    let pct = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{:.2} %", v * 100.0));
    eprintln!(
        "arbiter calibrate: tau {:.2} ({rule}): routing F1 {}, FNR {}, precision {}, recall {}, slow share {:.2} % -> {}",
        chosen.tau,
        pct(chosen.f1),
        pct(chosen.fnr),
        pct(chosen.precision),
        pct(chosen.recall),
        chosen.slow_share * 100.0,
        a.out.display()
    );
    if let Some(config) = &a.config {
        write_tau(config, chosen.tau)?;
        eprintln!("arbiter calibrate: wrote [gates] tau = {:.2} into {}", chosen.tau, config.display());
    }
    Ok(())
}

/// The run configuration `text` with `[gates] tau` set, every other line (comments
/// included) kept as it is: the `tau` line of the `[gates]` table is replaced (its trailing
/// comment kept), or added right under the table header, or a `[gates]` table is appended.
fn set_tau(text: &str, tau: f64) -> String {
    let new_line = format!("tau = {tau:.2}");
    let mut out: Vec<String> = Vec::new();
    let mut gates_header: Option<usize> = None;
    let (mut in_gates, mut replaced) = (false, false);
    for line in text.lines() {
        let t = line.trim_start();
        if t.starts_with('[') {
            in_gates = t.starts_with("[gates]");
            out.push(line.to_string());
            if in_gates && gates_header.is_none() {
                gates_header = Some(out.len() - 1);
            }
            continue;
        }
        let is_tau = t.strip_prefix("tau").is_some_and(|r| r.trim_start().starts_with('='));
        if in_gates && !replaced && is_tau {
            let comment = line.find('#').map(|i| format!("  {}", &line[i..])).unwrap_or_default();
            out.push(format!("{new_line}{comment}"));
            replaced = true;
            continue;
        }
        out.push(line.to_string());
    }
    if !replaced {
        match gates_header {
            Some(i) => out.insert(i + 1, new_line),
            None => out.extend([String::new(), "[gates]".to_string(), new_line]),
        }
    }
    out.join("\n") + "\n"
}

/// Writes [`set_tau`]'s result over `path`, after checking it still parses as a run
/// configuration.
fn write_tau(path: &Path, tau: f64) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let new_text = set_tau(&text, tau);
    let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
    dualpath_pipeline::PipelineConfig::from_toml(&new_text, &base).with_context(|| {
        format!("{} would not be a valid run configuration with tau = {tau}", path.display())
    })?;
    let tmp = path.with_extension("toml.tmp");
    std::fs::write(&tmp, &new_text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::set_tau;
    use dualpath_arbiter::ArbiterConfig;
    use dualpath_qwen3vl::checkpoint::preset_config;
    use dualpath_qwen3vl::Preset;

    #[test]
    fn each_small_arbiter_preset_reads_the_width_its_planner_preset_writes() {
        // The two crates spell the width on their own sides; this keeps them in step.
        for (arbiter, planner) in
            [(ArbiterConfig::tiny(), Preset::Tiny), (ArbiterConfig::small(), Preset::Small)]
        {
            assert_eq!(
                arbiter.feature_dim,
                preset_config(planner).vision_config.out_hidden_size,
                "{planner:?}"
            );
        }
    }

    #[test]
    fn tau_line_is_replaced_in_gates_only_and_comments_survive() {
        let text =
            "# head\n[models]\ntau = 9 # not this\n[gates]\n# why\ntau = 0.70 # keep me\ndeadline_ms = 5\n";
        let out = set_tau(text, 0.55);
        assert_eq!(
            out,
            "# head\n[models]\ntau = 9 # not this\n[gates]\n# why\ntau = 0.55  # keep me\ndeadline_ms = 5\n"
        );
    }

    #[test]
    fn tau_is_added_under_gates_or_with_a_new_table() {
        assert_eq!(set_tau("[gates]\ndeadline_ms = 5\n", 0.3), "[gates]\ntau = 0.30\ndeadline_ms = 5\n");
        assert_eq!(
            set_tau("[models]\nplanner = \"p\"\n", 0.3),
            "[models]\nplanner = \"p\"\n\n[gates]\ntau = 0.30\n"
        );
    }
}
