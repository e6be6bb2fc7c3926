//! The annotation run: facts and complexity for every frame, action-anchored
//! expert annotation of the complex ones on worker threads, a resumable
//! journal, the splits by scene seed, the report and the audit.
//!
//! Resumability: every finished sample is appended to `annotations.jsonl`
//! and flushed before the next one is taken; a restarted run reads the journal
//! (dropping a torn last line), skips every id in it and annotates the rest.
//! A sample stopped by the request budget is not journalled, so it is the
//! first one a later run takes.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use dualpath_scot::{f1_per, parse_scot, validate, MetaAction, PerceptionItems, Scot};
use dualpath_world::dataset::WorldLine;

use crate::expert::{assemble, AnnotationRequest, Expert, ExpertError, Feedback};
use crate::facts::{engine_facts, EngineConfig, EngineFacts, Risk};
use crate::input::{load, read_mask, InputError, Sample};

/// Errors that stop the run (a bad item never does).
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The input folder could not be read.
    #[error(transparent)]
    Input(#[from] InputError),
    /// An output file could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> EngineError + '_ {
    move |source| EngineError::Io { path: path.to_path_buf(), source }
}

/// How samples are split by scene seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SplitConfig {
    /// Share of seeds in `train`.
    pub train: f64,
    /// Share of seeds in `val` (the rest is `test`).
    pub val: f64,
}

impl Default for SplitConfig {
    fn default() -> Self {
        SplitConfig { train: 0.8, val: 0.1 }
    }
}

/// The split of a scene seed: a hash of the seed, so a seed is in exactly one
/// split whatever else the dataset holds.
pub fn split_of(seed: u64, cfg: &SplitConfig) -> &'static str {
    let x = dualpath_world::dataset::scene_seed(0x5711_7000, seed) % 10_000;
    let u = x as f64 / 10_000.0;
    if u < cfg.train {
        "train"
    } else if u < cfg.train + cfg.val {
        "val"
    } else {
        "test"
    }
}

/// Settings of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnnotateConfig {
    /// Filter and labeller settings.
    pub engine: EngineConfig,
    /// Re-asks after a failing annotation before it is dropped.
    pub reasks: u32,
    /// Concurrent expert workers.
    pub jobs: usize,
    /// Split shares.
    pub splits: SplitConfig,
}

impl Default for AnnotateConfig {
    fn default() -> Self {
        AnnotateConfig { engine: EngineConfig::default(), reasks: 2, jobs: 4, splits: SplitConfig::default() }
    }
}

/// Outcome of one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Simple scene: labelled with the action only, no expert call.
    Simple,
    /// Complex scene with a passing S-CoT.
    Annotated,
    /// Complex scene whose every answer failed; no label.
    Dropped,
}

/// One journal line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournalRecord {
    /// Frame id.
    pub id: String,
    /// Outcome.
    pub status: Status,
    /// The complexity label.
    pub complex: bool,
    /// Risk dimensions behind it.
    pub risk: Risk,
    /// Meta-action of the logged trajectory.
    pub reference: MetaAction,
    /// The label's action (the S-CoT's for annotated samples).
    pub action: MetaAction,
    /// The S-CoT text (annotated samples).
    pub scot: Option<String>,
    /// Expert calls spent.
    pub calls: u32,
    /// Re-asks among them.
    pub reasks: u32,
    /// Whether the expert revised the anchored action on a re-ask.
    pub revised: bool,
    /// Whether the first complete answer passed the validator.
    pub first_pass: bool,
    /// Rule ids broken by rejected answers (`format` for unparseable ones).
    pub violations_seen: Vec<String>,
    /// Why it was dropped.
    pub error: Option<String>,
}

enum Outcome {
    Done(JournalRecord),
    Pending,
}

/// Annotates one complex sample: action first, then the rationale, re-asked up to `reasks` times.
pub fn annotate_complex(
    expert: &dyn Expert,
    req: &AnnotationRequest,
    reasks: u32,
    risk: Risk,
) -> Option<JournalRecord> {
    let f = &req.facts;
    let mut rec = JournalRecord {
        id: req.id.clone(),
        status: Status::Dropped,
        complex: true,
        risk,
        reference: f.reference,
        action: f.reference,
        scot: None,
        calls: 0,
        reasks: 0,
        revised: false,
        first_pass: false,
        violations_seen: vec![],
        error: None,
    };
    let mut action = None;
    for k in 0..=reasks {
        rec.calls += 1;
        if k > 0 {
            rec.reasks += 1;
        }
        match expert.choose_action(req) {
            Ok(a) => {
                action = Some(a);
                break;
            }
            // Budget spent or endpoint down: leave the sample for a later run.
            Err(ExpertError::BudgetExhausted | ExpertError::Transport { .. }) => return None,
            Err(e) => rec.error = Some(e.to_string()),
        }
    }
    let Some(anchor) = action else { return Some(rec) };
    rec.action = anchor;
    let mut feedback: Option<Feedback> = None;
    for k in 0..=reasks {
        rec.calls += 1;
        if k > 0 {
            rec.reasks += 1;
        }
        let answer = match expert.rationale(req, anchor, feedback.as_ref()) {
            Ok(a) => a,
            // Budget spent or endpoint down: leave the sample for a later run.
            Err(ExpertError::BudgetExhausted | ExpertError::Transport { .. }) => return None,
            Err(e) => {
                rec.error = Some(e.to_string());
                continue;
            }
        };
        let (text, revised) = assemble(&answer, anchor);
        match parse_scot(&text) {
            Err(e) => {
                rec.violations_seen.push("format".into());
                rec.error = Some(format!("format: {e}"));
                feedback = Some(Feedback::Format(e.to_string()));
            }
            Ok(scot) => {
                let v = validate(&scot);
                if v.is_empty() {
                    rec.first_pass = k == 0;
                    rec.status = Status::Annotated;
                    rec.revised = revised.is_some() && scot.action != anchor;
                    rec.action = scot.action;
                    rec.scot = Some(scot.to_string());
                    rec.error = None;
                    return Some(rec);
                }
                rec.violations_seen.extend(v.ids().into_iter().map(str::to_string));
                rec.error = Some(format!("violations: {}", v.ids().join(", ")));
                feedback = Some(Feedback::Violations(v.ids()));
            }
        }
    }
    Some(rec)
}

/// The reference meta-action of a sample: the dataset's label (the world's
/// expert rollout) when present, else the thresholds applied to the logged
/// ego-frame trajectory.
pub fn reference_of(sample: &Sample) -> MetaAction {
    if let Some(w) = &sample.world {
        return w.rollout.action;
    }
    let poses: Vec<dualpath_world::sim::Pose> = sample
        .priors
        .ego_future
        .iter()
        .map(|p| dualpath_world::sim::Pose { t: p.t, s: p.x, y: p.y, heading: p.heading, speed: p.speed })
        .collect();
    if poses.is_empty() {
        return MetaAction::MINIMAL_RISK;
    }
    dualpath_world::reference_action(&poses, &dualpath_world::ActionThresholds::default())
}

/// Facts of one sample (reads its mask).
pub fn sample_facts(dir: &Path, cfg: &EngineConfig, s: &Sample) -> Result<EngineFacts, InputError> {
    let p = &s.priors;
    let mask = read_mask(&dir.join(&p.mask), p.camera.width, p.camera.height)?;
    Ok(engine_facts(cfg, p, &mask, s.scene.ego.speed_mps, &s.scene.command, reference_of(s)))
}

/// Reads the journal, dropping a torn last line; returns the records by id.
pub fn read_journal(path: &Path) -> Result<HashMap<String, JournalRecord>, EngineError> {
    let mut out = HashMap::new();
    if !path.exists() {
        return Ok(out);
    }
    let text = fs::read_to_string(path).map_err(io_err(path))?;
    let complete = match text.rfind('\n') {
        Some(i) => &text[..=i],
        None => "",
    };
    if complete.len() != text.len() {
        tracing::warn!(path = %path.display(), "dropping a torn last journal line");
        fs::write(path, complete).map_err(io_err(path))?;
    }
    for (i, line) in complete.lines().enumerate() {
        match serde_json::from_str::<JournalRecord>(line) {
            Ok(r) => {
                out.insert(r.id.clone(), r);
            }
            Err(e) => {
                tracing::warn!(path = %path.display(), line = i + 1, error = %e, "skipping a bad journal line")
            }
        }
    }
    Ok(out)
}

/// Summary of a run.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    /// Frames in the input with priors.
    pub samples: usize,
    /// Input problems (bad lines, unreadable masks), each skipped.
    pub input_errors: usize,
    /// Records already in the journal when the run started.
    pub resumed: usize,
    /// Samples left for a later run (request budget spent or endpoint down).
    pub pending: usize,
    /// Simple samples.
    pub simple: usize,
    /// Complex samples annotated.
    pub annotated: usize,
    /// Complex samples dropped after every re-ask.
    pub dropped: usize,
    /// Annotated samples whose expert revised the anchored action.
    pub revised_actions: usize,
    /// Complex samples whose first answer passed.
    pub first_pass: usize,
    /// Expert calls per complex sample (mean).
    pub calls_per_complex_sample: Option<f64>,
    /// Expert calls per sample over all samples (mean).
    pub calls_per_sample: Option<f64>,
    /// Counts of rules broken by rejected answers.
    pub rule_triggers: BTreeMap<String, usize>,
    /// Complex samples per risk dimension.
    pub risk: BTreeMap<String, usize>,
    /// Per split: frames, simple, complex, seeds.
    pub splits: BTreeMap<String, SplitCounts>,
}

/// Counts of one split.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SplitCounts {
    /// Frames written.
    pub frames: usize,
    /// Simple frames.
    pub simple: usize,
    /// Complex frames.
    pub complex: usize,
    /// Distinct scene seeds.
    pub seeds: usize,
}

/// Audit against the world's ground truth.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Audit {
    /// Annotated complex samples with ground truth.
    pub audited: usize,
    /// Share whose perception items all match the truth and whose action equals the expert driver's.
    pub cot_accuracy: Option<f64>,
    /// Mean F1 of perception items against the truth.
    pub f1_per: Option<f64>,
    /// Share whose action equals the expert driver's.
    pub action_accuracy: Option<f64>,
    /// Per field, share matching the truth.
    pub field_accuracy: BTreeMap<String, f64>,
    /// Passing / complex samples (dropped ones fail): the LCS of the engine's output.
    pub lcs: Option<f64>,
    /// First answers passing / complex samples: the LCS of the expert alone.
    pub lcs_first_answer: Option<f64>,
    /// Share of samples whose complexity label matches the one the truth gives.
    pub complexity_agreement: Option<f64>,
}

fn ratio(a: usize, b: usize) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

/// The audit of the journal against the world's truth.
pub fn audit(samples: &[Sample], records: &HashMap<String, JournalRecord>, cfg: &EngineConfig) -> Audit {
    let mut a = Audit::default();
    let (mut correct, mut f1_sum, mut action_ok) = (0usize, 0.0, 0usize);
    let mut fields: BTreeMap<String, usize> = BTreeMap::new();
    let (mut complex, mut passing, mut first, mut agree, mut labelled) = (0, 0, 0, 0, 0);
    for s in samples {
        let Some(r) = records.get(&s.scene.id) else { continue };
        labelled += 1;
        if let Some(w) = &s.world {
            let t = &w.truth;
            let truth_risk = crate::facts::risk_of(
                cfg,
                &t.environment,
                &t.lanes,
                &t.objects,
                &t.critical_objects,
                w.rollout.action,
            );
            agree += usize::from(truth_risk.complex() == r.complex);
        }
        if r.complex {
            complex += 1;
            passing += usize::from(r.status == Status::Annotated);
            first += usize::from(r.first_pass);
        }
        let (Some(w), Some(text)) = (&s.world, &r.scot) else { continue };
        let Ok(ann) = parse_scot(text) else { continue };
        let Some(gt) = truth_scot(w, &ann) else { continue };
        a.audited += 1;
        let (pi, gi) = (PerceptionItems::of(&ann), PerceptionItems::of(&gt));
        f1_sum += f1_per(&pi, &gi);
        let action = ann.action == w.rollout.action;
        action_ok += usize::from(action);
        correct += usize::from(pi == gi && action);
        let e = (&ann.environment, &gt.environment);
        let l = (&ann.lanes, &gt.lanes);
        for (name, ok) in [
            ("weather", e.0.weather == e.1.weather),
            ("lighting", e.0.lighting == e.1.lighting),
            ("visibility", e.0.visibility == e.1.visibility),
            ("signal", e.0.signal == e.1.signal),
            ("zone", e.0.zone == e.1.zone),
            ("lane_left", l.0.left == l.1.left),
            ("lane_current", l.0.current == l.1.current),
            ("lane_right", l.0.right == l.1.right),
            ("route", l.0.route == l.1.route),
            ("critical_objects", ann.critical_objects() == gt.critical_objects()),
            ("action", action),
        ] {
            *fields.entry(name.to_string()).or_insert(0) += usize::from(ok);
        }
    }
    a.cot_accuracy = ratio(correct, a.audited);
    a.f1_per = (a.audited > 0).then(|| f1_sum / a.audited as f64);
    a.action_accuracy = ratio(action_ok, a.audited);
    a.field_accuracy = fields.into_iter().map(|(k, v)| (k, v as f64 / a.audited.max(1) as f64)).collect();
    a.lcs = ratio(passing, complex);
    a.lcs_first_answer = ratio(first, complex);
    a.complexity_agreement = ratio(agree, labelled);
    a
}

/// The world's truth as an S-CoT with the annotation's intention and reasoning
/// (only the perception items and the action are compared).
fn truth_scot(w: &WorldLine, ann: &Scot) -> Option<Scot> {
    let t = &w.truth;
    Scot::new(
        t.environment,
        t.critical_objects.clone(),
        t.lanes,
        ann.intention,
        ann.reasoning.clone(),
        w.rollout.action,
    )
    .ok()
}

/// The labels-file line of a record, written by `dualpath_scot::Label` (the one
/// owner of the format). Fails only if a journal's S-CoT text no longer parses.
fn label_line(r: &JournalRecord) -> Result<String, dualpath_scot::ParseError> {
    let scot = r.scot.as_deref().map(dualpath_scot::parse_scot).transpose()?;
    let label = dualpath_scot::Label { id: r.id.clone(), complex: r.complex, action: r.action, scot };
    Ok(serde_json::to_string(&label).expect("a label serialises"))
}

fn link_or_copy(from: &Path, to: &Path) -> std::io::Result<()> {
    if to.exists() {
        return Ok(());
    }
    if let Some(parent) = to.parent() {
        fs::create_dir_all(parent)?;
    }
    fs::hard_link(from, to).or_else(|_| fs::copy(from, to).map(|_| ()))
}

/// Runs the engine over `input`, writing into `out`. `progress` is called once per finished sample.
pub fn run(
    input: &Path,
    out: &Path,
    expert: &dyn Expert,
    cfg: &AnnotateConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(Report, Audit), EngineError> {
    let data = load(input)?;
    for e in &data.errors {
        tracing::warn!("{e}");
    }
    fs::create_dir_all(out).map_err(io_err(out))?;
    let journal_path = out.join("annotations.jsonl");
    let mut records = read_journal(&journal_path)?;
    let mut report = Report {
        samples: data.samples.len(),
        input_errors: data.errors.len(),
        resumed: records.len(),
        ..Report::default()
    };
    let todo: Vec<&Sample> = data.samples.iter().filter(|s| !records.contains_key(&s.scene.id)).collect();
    let total = todo.len();
    let mut journal =
        OpenOptions::new().create(true).append(true).open(&journal_path).map_err(io_err(&journal_path))?;

    let (task_tx, task_rx) = crossbeam::channel::bounded::<&Sample>(cfg.jobs * 2);
    let (done_tx, done_rx) = crossbeam::channel::unbounded::<Result<Outcome, InputError>>();
    let mut bad_inputs = 0usize;
    let mut pending = 0usize;
    let dir = data.dir.as_path();
    let write_result: Result<(), EngineError> = std::thread::scope(|scope| {
        for _ in 0..cfg.jobs.max(1) {
            let (task_rx, done_tx) = (task_rx.clone(), done_tx.clone());
            scope.spawn(move || {
                for s in task_rx.iter() {
                    let result = sample_facts(dir, &cfg.engine, s).map(|facts| {
                        let risk = facts.risk;
                        if !risk.complex() {
                            let reference = facts.reference;
                            return Outcome::Done(JournalRecord {
                                id: s.scene.id.clone(),
                                status: Status::Simple,
                                complex: false,
                                risk,
                                reference,
                                action: reference,
                                scot: None,
                                calls: 0,
                                reasks: 0,
                                revised: false,
                                first_pass: false,
                                violations_seen: vec![],
                                error: None,
                            });
                        }
                        let req = AnnotationRequest {
                            id: s.scene.id.clone(),
                            image: dir.join(&s.scene.image),
                            facts,
                        };
                        match annotate_complex(expert, &req, cfg.reasks, risk) {
                            Some(r) => Outcome::Done(r),
                            None => Outcome::Pending,
                        }
                    });
                    if done_tx.send(result).is_err() {
                        return;
                    }
                }
            });
        }
        drop(done_tx);
        let feeder = scope.spawn(move || {
            for s in todo {
                if task_tx.send(s).is_err() {
                    return;
                }
            }
        });
        let mut finished = 0usize;
        for result in done_rx.iter() {
            finished += 1;
            match result {
                Ok(Outcome::Done(r)) => {
                    let line = serde_json::to_string(&r).expect("record serialises");
                    journal
                        .write_all(line.as_bytes())
                        .and_then(|_| journal.write_all(b"\n"))
                        .and_then(|_| journal.flush())
                        .map_err(io_err(&journal_path))?;
                    records.insert(r.id.clone(), r);
                }
                Ok(Outcome::Pending) => pending += 1,
                Err(e) => {
                    tracing::warn!("{e}");
                    bad_inputs += 1;
                }
            }
            progress(finished, total);
        }
        let _ = feeder.join();
        Ok(())
    });
    write_result?;
    report.input_errors += bad_inputs;
    report.pending = pending;

    // Counts.
    let mut complex_calls = 0u64;
    let mut all_calls = 0u64;
    for s in &data.samples {
        let Some(r) = records.get(&s.scene.id) else { continue };
        all_calls += r.calls as u64;
        match r.status {
            Status::Simple => report.simple += 1,
            Status::Annotated => report.annotated += 1,
            Status::Dropped => report.dropped += 1,
        }
        if r.complex {
            complex_calls += r.calls as u64;
            report.first_pass += usize::from(r.first_pass);
            for (name, on) in [
                ("environment", r.risk.environment),
                ("density", r.risk.density),
                ("strategic", r.risk.strategic),
            ] {
                *report.risk.entry(name.to_string()).or_insert(0) += usize::from(on);
            }
        }
        report.revised_actions += usize::from(r.revised);
        for v in &r.violations_seen {
            *report.rule_triggers.entry(v.clone()).or_insert(0) += 1;
        }
    }
    let complex = report.annotated + report.dropped;
    report.calls_per_complex_sample = (complex > 0).then(|| complex_calls as f64 / complex as f64);
    let labelled = complex + report.simple;
    report.calls_per_sample = (labelled > 0).then(|| all_calls as f64 / labelled as f64);

    // Splits and labels.
    let mut all_labels = String::new();
    let mut per_split: BTreeMap<&str, (String, String, HashSet<u64>, SplitCounts, String)> = BTreeMap::new();
    for s in &data.samples {
        let Some(r) = records.get(&s.scene.id) else { continue };
        if r.status == Status::Dropped {
            continue;
        }
        let line = match label_line(r) {
            Ok(line) => line,
            Err(e) => {
                tracing::warn!(id = %r.id, error = %e, "journal S-CoT does not parse; label left out");
                continue;
            }
        };
        all_labels.push_str(&line);
        all_labels.push('\n');
        let seed = s.world.as_ref().map_or_else(|| fallback_seed(&s.scene.id), |w| w.seed);
        let split = split_of(seed, &cfg.splits);
        let e = per_split.entry(split).or_default();
        e.0.push_str(&s.scene_text);
        e.0.push('\n');
        e.1.push_str(&line);
        e.1.push('\n');
        e.2.insert(seed);
        if let Some(w) = &s.world {
            // The object list travels with the split (the IDM+MOBIL baseline plans on it).
            e.4.push_str(&serde_json::to_string(w).expect("world line serialises"));
            e.4.push('\n');
        }
        e.3.frames += 1;
        if r.complex {
            e.3.complex += 1;
        } else {
            e.3.simple += 1;
        }
        let from = data.dir.join(&s.scene.image);
        let to = out.join(split).join(&s.scene.image);
        if let Err(err) = link_or_copy(&from, &to) {
            tracing::warn!(image = %from.display(), error = %err, "cannot copy image into the split");
        }
    }
    let write = |path: PathBuf, text: &str| -> Result<(), EngineError> {
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).map_err(io_err(parent))?;
        }
        fs::write(&path, text).map_err(io_err(&path))
    };
    write(out.join("labels.jsonl"), &all_labels)?;
    for split in ["train", "val", "test"] {
        let (scenes, labels, seeds, mut counts, world) = per_split.remove(split).unwrap_or_default();
        write(out.join(split).join("scenes.jsonl"), &scenes)?;
        write(out.join(split).join("world.jsonl"), &world)?;
        write(out.join(split).join("labels.jsonl"), &labels)?;
        counts.seeds = seeds.len();
        report.splits.insert(split.to_string(), counts);
    }
    let audit = audit(&data.samples, &records, &cfg.engine);
    write(out.join("report.json"), &serde_json::to_string_pretty(&report).expect("report serialises"))?;
    write(out.join("audit.json"), &serde_json::to_string_pretty(&audit).expect("audit serialises"))?;
    Ok((report, audit))
}

/// A split key for frames without a world line: the id up to its last `_`
/// (ids of one scene share that prefix), hashed.
fn fallback_seed(id: &str) -> u64 {
    let key = id.rsplit_once('_').map_or(id, |(a, _)| a);
    key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// Reads journal-compatible JSON lines from a reader (for tests and tools).
pub fn records_from(reader: impl BufRead) -> Vec<JournalRecord> {
    reader.lines().map_while(Result::ok).filter_map(|l| serde_json::from_str(&l).ok()).collect()
}

/// Opens a journal for reading records.
pub fn open_records(path: &Path) -> Result<Vec<JournalRecord>, EngineError> {
    let f = File::open(path).map_err(io_err(path))?;
    Ok(records_from(BufReader::new(f)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::TemplateExpert;
    use dualpath_world::dataset::{generate_clip, DatasetWriter, GenConfig};
    use dualpath_world::Camera;

    fn dataset(dir: &Path, scenes: u64) {
        let cfg = GenConfig {
            seed: 9,
            camera: Camera::with_size(160, 80),
            frames_per_scene: 2,
            ..GenConfig::default()
        };
        let mut w = DatasetWriter::create(dir).unwrap();
        for i in 0..scenes {
            for g in generate_clip(&cfg, i, i * 2, 2) {
                w.write(&g).unwrap();
            }
        }
        w.finish().unwrap();
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("dualpath-engine-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn run_labels_every_frame_once_and_resumes_after_a_kill() {
        let (input, out) = (tmp("in"), tmp("out"));
        dataset(&input, 8);
        let cfg = AnnotateConfig { jobs: 2, ..AnnotateConfig::default() };
        let (full, _) = run(&input, &out, &TemplateExpert, &cfg, &|_, _| {}).unwrap();
        assert_eq!(full.samples, 16);
        assert_eq!(full.simple + full.annotated + full.dropped, 16);
        let journal = fs::read_to_string(out.join("annotations.jsonl")).unwrap();
        let lines: Vec<&str> = journal.lines().collect();
        assert_eq!(lines.len(), 16);

        // A killed run: five records and a torn sixth line.
        let out2 = tmp("out2");
        fs::create_dir_all(&out2).unwrap();
        let partial = format!("{}\n{}", lines[..5].join("\n"), &lines[5][..lines[5].len() / 2]);
        fs::write(out2.join("annotations.jsonl"), partial).unwrap();
        let (resumed, _) = run(&input, &out2, &TemplateExpert, &cfg, &|_, _| {}).unwrap();
        assert_eq!(resumed.resumed, 5);
        let ids: Vec<String> =
            open_records(&out2.join("annotations.jsonl")).unwrap().into_iter().map(|r| r.id).collect();
        let unique: HashSet<_> = ids.iter().collect();
        assert_eq!((ids.len(), unique.len()), (16, 16), "nothing annotated twice, nothing lost");
        assert_eq!(
            fs::read_to_string(out.join("labels.jsonl")).unwrap().lines().count(),
            fs::read_to_string(out2.join("labels.jsonl")).unwrap().lines().count()
        );

        // Splits: no seed in two of them; every split label parses.
        let mut seen: HashMap<u64, String> = HashMap::new();
        for split in ["train", "val", "test"] {
            let world = fs::read_to_string(out.join(split).join("world.jsonl")).unwrap();
            for line in world.lines() {
                let w: WorldLine = serde_json::from_str(line).unwrap();
                if let Some(other) = seen.insert(w.seed, split.to_string()) {
                    assert_eq!(other, split, "seed {} in two splits", w.seed);
                }
            }
            let labels = fs::read_to_string(out.join(split).join("labels.jsonl")).unwrap();
            let scenes = fs::read_to_string(out.join(split).join("scenes.jsonl")).unwrap();
            assert_eq!(labels.lines().count(), scenes.lines().count());
            for line in labels.lines() {
                let v: serde_json::Value = serde_json::from_str(line).unwrap();
                if let Some(text) = v["scot"].as_str() {
                    assert!(validate(&parse_scot(text).unwrap()).is_empty());
                }
            }
        }
        for d in [input, out, out2] {
            fs::remove_dir_all(d).unwrap();
        }
    }

    #[test]
    fn a_bad_priors_line_and_a_missing_mask_are_skipped() {
        let (input, out) = (tmp("bad-in"), tmp("bad-out"));
        dataset(&input, 2);
        let priors = fs::read_to_string(input.join("priors.jsonl")).unwrap();
        fs::write(input.join("priors.jsonl"), format!("{{not json\n{priors}")).unwrap();
        fs::remove_file(input.join("masks/f000001.png")).unwrap();
        let (report, _) = run(&input, &out, &TemplateExpert, &AnnotateConfig::default(), &|_, _| {}).unwrap();
        assert_eq!(report.samples, 4);
        assert_eq!(report.input_errors, 2);
        assert_eq!(report.simple + report.annotated + report.dropped, 3);
        for d in [input, out] {
            fs::remove_dir_all(d).unwrap();
        }
    }

    #[test]
    fn splits_are_a_function_of_the_seed() {
        let cfg = SplitConfig::default();
        let counts = (0..2000u64).fold([0usize; 3], |mut c, s| {
            c[match split_of(s, &cfg) {
                "train" => 0,
                "val" => 1,
                _ => 2,
            }] += 1;
            c
        });
        assert!(counts[0] > 1500 && counts[0] < 1700, "{counts:?}");
        assert!(counts[1] > 140 && counts[2] > 140, "{counts:?}");
        assert_eq!(split_of(42, &cfg), split_of(42, &cfg));
    }
}
