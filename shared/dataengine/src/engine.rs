//! The annotation run: facts and complexity for every frame, action-anchored
//! expert annotation of the complex ones on worker threads, a resumable
//! journal, the splits by scene seed, the report and the audit.
//!
//! Resumability: every finished sample is appended to `annotations.jsonl`
//! before the next one is taken; a restarted run reads the journal (dropping
//! a torn last line), skips every id in it and annotates the rest. A sample
//! stopped by the request budget or an unreachable endpoint is not
//! journalled, so a later run takes it.
//!
//! Memory is bounded: the input folder and the journal are indexed by byte
//! offset ([`crate::input::Dataset`], [`Journal`]), each sample is read when
//! a worker takes it, and the split files, the report and the audit are
//! written while the index is walked once more.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use dualpath_scot::{parse_scot, scene_violations, validate, MetaAction};

use crate::audit::{Audit, Auditor};
use crate::expert::{assemble, check_action_answer, AnnotationRequest, Expert, ExpertError, Problem, Reask};
use crate::facts::{engine_facts, EngineConfig, EngineFacts, Risk};
use crate::input::{read_depth, read_mask, Dataset, InputError, Sample};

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
    /// The journal could not be read back.
    #[error("{path}: {message}")]
    Journal {
        /// The journal.
        path: PathBuf,
        /// Why.
        message: String,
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
    /// Re-asks after a failing answer (per step) before the sample is dropped.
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

/// One journal line. Lines of older engines carry a `revised` field, which is
/// ignored; see [`Journal::open`] for their relabelled records.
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
    /// Meta-action of the logged trajectory (the expert driver's).
    pub reference: MetaAction,
    /// The label's action: always the reference.
    pub action: MetaAction,
    /// The S-CoT text (annotated samples).
    pub scot: Option<String>,
    /// Expert calls spent.
    pub calls: u32,
    /// Re-asks among them.
    pub reasks: u32,
    /// Whether both steps' first answers were accepted (no re-ask).
    pub first_pass: bool,
    /// Why answers were rejected: rule ids, `format`, `truncated`, `action_changed`.
    pub violations_seen: Vec<String>,
    /// For a dropped sample: the scene rules the anchored action breaks under
    /// the facts of the last answer that parsed (a conflict no re-ask resolved).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub anchored_conflicts: Vec<String>,
    /// Why it was dropped.
    pub error: Option<String>,
}

impl JournalRecord {
    fn new(id: &str, status: Status, complex: bool, risk: Risk, reference: MetaAction) -> Self {
        JournalRecord {
            id: id.to_string(),
            status,
            complex,
            risk,
            reference,
            action: reference,
            scot: None,
            calls: 0,
            reasks: 0,
            first_pass: false,
            violations_seen: vec![],
            anchored_conflicts: vec![],
            error: None,
        }
    }

    fn reject(&mut self, problem: &Problem) {
        self.violations_seen.extend(problem.ids().into_iter().map(str::to_string));
        self.error = Some(problem.to_string());
    }
}

/// An expert answer or what stood in for it: a truncated answer is judged
/// (as truncated); any other failure ends the sample's annotation.
fn answer_of(result: Result<String, ExpertError>) -> Result<Result<String, Reask>, ExpertError> {
    match result {
        Ok(text) => Ok(Ok(text)),
        Err(ExpertError::Truncated { answer }) => {
            Ok(Err(Reask { previous: answer, problem: Problem::Truncated }))
        }
        Err(e) => Err(e),
    }
}

/// Annotates one complex sample: the action first (it must be the anchored
/// one, the expert driver's), then the rationale, each step re-asked up to
/// `reasks` times with the previous answer and what was wrong with it.
///
/// Returns the journal record (annotated or dropped), or the expert error that
/// left the sample unfinished (budget spent, endpoint down or refusing, an
/// unreadable image): such a sample is not journalled.
pub fn annotate_complex(
    expert: &dyn Expert,
    req: &AnnotationRequest,
    reasks: u32,
    risk: Risk,
) -> Result<JournalRecord, ExpertError> {
    let anchor = req.facts.reference;
    let mut rec = JournalRecord::new(&req.id, Status::Dropped, true, risk, anchor);
    let mut reask: Option<Reask> = None;
    let mut confirmed = false;
    for k in 0..=reasks {
        rec.calls += 1;
        rec.reasks += u32::from(k > 0);
        let rejected = match answer_of(expert.choose_action(req, reask.as_ref()))? {
            Ok(text) => match check_action_answer(&text, anchor) {
                Ok(()) => {
                    confirmed = true;
                    break;
                }
                Err(problem) => Reask { previous: text, problem },
            },
            Err(truncated) => truncated,
        };
        rec.reject(&rejected.problem);
        reask = Some(rejected);
        if !expert.reask_can_help() {
            break;
        }
    }
    if !confirmed {
        return Ok(rec);
    }
    let step1_first = rec.calls == 1;
    let mut reask: Option<Reask> = None;
    for k in 0..=reasks {
        rec.calls += 1;
        rec.reasks += u32::from(k > 0);
        let rejected = match answer_of(expert.rationale(req, anchor, reask.as_ref()))? {
            Err(truncated) => truncated,
            Ok(answer) => match assemble(&answer, anchor).map(|text| parse_scot(&text)) {
                Err(problem) => Reask { previous: answer, problem },
                Ok(Err(e)) => Reask { previous: answer, problem: Problem::Format(e.to_string()) },
                Ok(Ok(scot)) => {
                    let v = validate(&scot);
                    if v.is_empty() {
                        rec.first_pass = step1_first && k == 0;
                        rec.status = Status::Annotated;
                        rec.scot = Some(scot.to_string());
                        rec.anchored_conflicts.clear();
                        rec.error = None;
                        return Ok(rec);
                    }
                    rec.anchored_conflicts =
                        scene_violations(&scot, anchor).ids().into_iter().map(str::to_string).collect();
                    Reask { previous: answer, problem: Problem::Violations(v.ids()) }
                }
            },
        };
        rec.reject(&rejected.problem);
        reask = Some(rejected);
        if !expert.reask_can_help() {
            break;
        }
    }
    Ok(rec)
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
    // The frame's id on every placement the filter logs.
    let _span = tracing::debug_span!("frame", id = %p.id).entered();
    let mask = read_mask(&dir.join(&p.mask), p.camera.width, p.camera.height)?;
    let depth =
        p.depth.as_ref().map(|d| read_depth(&dir.join(d), p.camera.width, p.camera.height)).transpose()?;
    Ok(engine_facts(
        cfg,
        p,
        &mask,
        depth.as_deref(),
        s.scene.ego.speed_mps,
        &s.scene.command,
        reference_of(s),
    ))
}

/// The journal, indexed by id: each record's byte range in the file, read
/// back when needed, so a long run holds no records in memory.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
    index: HashMap<String, (u64, u32)>,
    end: u64,
}

/// What [`Journal::open`] found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct JournalScan {
    /// Records indexed (the samples a run skips).
    pub records: usize,
    /// Records of an older engine whose label action is not the reference (a
    /// re-ask once could revise it): not indexed, so the sample is annotated
    /// again and the new record, appended later, is the one that counts.
    pub stale: usize,
    /// Lines that are not a record, skipped.
    pub bad_lines: usize,
    /// Whether a torn last line was cut off.
    pub torn: bool,
}

impl Journal {
    /// Opens (or creates) the journal, cutting off a torn last line (one
    /// without its line break: the run that wrote it was killed) and indexing
    /// every record. A later line for the same id replaces an earlier one.
    pub fn open(path: &Path) -> Result<(Journal, JournalScan), EngineError> {
        let file =
            OpenOptions::new().create(true).read(true).append(true).open(path).map_err(io_err(path))?;
        let mut scan = JournalScan::default();
        let mut index = HashMap::new();
        let mut reader = BufReader::new(&file);
        let (mut offset, mut number, mut buf) = (0u64, 0usize, Vec::new());
        loop {
            buf.clear();
            let n = reader.read_until(b'\n', &mut buf).map_err(io_err(path))?;
            if n == 0 {
                break;
            }
            number += 1;
            let Some(body) = buf.strip_suffix(b"\n") else {
                tracing::warn!(path = %path.display(), line = number, "dropping a torn last journal line");
                file.set_len(offset).map_err(io_err(path))?;
                scan.torn = true;
                break;
            };
            let span = (offset, body.len() as u32);
            offset += n as u64;
            if body.iter().all(u8::is_ascii_whitespace) {
                continue;
            }
            match serde_json::from_slice::<JournalRecord>(body) {
                Ok(r) if r.status == Status::Annotated && r.action != r.reference => {
                    scan.stale += 1;
                    index.remove(&r.id);
                }
                Ok(r) => {
                    index.insert(r.id, span);
                }
                Err(e) => {
                    scan.bad_lines += 1;
                    tracing::warn!(path = %path.display(), line = number, error = %e, "skipping a bad journal line")
                }
            }
        }
        drop(reader);
        if scan.stale > 0 {
            tracing::warn!(
                path = %path.display(),
                records = scan.stale,
                "journal records whose label action is not the expert driver's (an older engine's revisions): annotating them again"
            );
        }
        scan.records = index.len();
        Ok((Journal { path: path.to_path_buf(), file, index, end: offset }, scan))
    }

    /// Whether `id` has a record.
    pub fn contains(&self, id: &str) -> bool {
        self.index.contains_key(id)
    }

    /// Records indexed.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether no record is indexed.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Appends a record as one line, written through before the next is taken.
    pub fn append(&mut self, record: &JournalRecord) -> Result<(), EngineError> {
        let mut line = serde_json::to_string(record).expect("record serialises");
        let len = line.len() as u32;
        line.push('\n');
        self.file.write_all(line.as_bytes()).and_then(|_| self.file.flush()).map_err(io_err(&self.path))?;
        self.index.insert(record.id.clone(), (self.end, len));
        self.end += line.len() as u64;
        Ok(())
    }

    /// Reads the record of `id` back from the file.
    pub fn get(&self, id: &str) -> Result<Option<JournalRecord>, EngineError> {
        let Some(&(offset, len)) = self.index.get(id) else { return Ok(None) };
        let mut buf = vec![0u8; len as usize];
        let mut f = &self.file;
        f.seek(SeekFrom::Start(offset)).and_then(|_| f.read_exact(&mut buf)).map_err(io_err(&self.path))?;
        serde_json::from_slice(&buf).map(Some).map_err(|e| EngineError::Journal {
            path: self.path.clone(),
            message: format!("record of `{id}` at byte {offset} no longer parses: {e}"),
        })
    }
}

/// Why a run stopped before it took every sample.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum Stopped {
    /// The circuit breaker opened: the endpoint could not be reached.
    EndpointDown {
        /// Consecutive connection failures.
        failures: u32,
    },
    /// The endpoint refused requests in a way every request repeats.
    Rejected {
        /// HTTP status.
        status: u16,
        /// The start of the response body.
        body: String,
    },
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Stopped::EndpointDown { failures } => {
                write!(f, "the endpoint could not be reached ({failures} consecutive connection failures)")
            }
            Stopped::Rejected { status, body } => {
                write!(f, "the endpoint rejected the request with HTTP {status}: {body}")
            }
        }
    }
}

/// Summary of a run.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    /// Frames in the input with priors.
    pub samples: usize,
    /// Input problems (bad lines, unreadable masks or images), each skipped.
    pub input_errors: usize,
    /// Records already in the journal when the run started.
    pub resumed: usize,
    /// Journal records of an older engine that labelled an action other than
    /// the expert driver's; annotated again by this run.
    pub stale_records: usize,
    /// Samples this run set out to annotate (not in the journal).
    pub todo: usize,
    /// Complex samples this run finished (annotated or dropped): what the
    /// expert got done. Pending samples are always complex ones.
    pub expert_finished: usize,
    /// Samples left for a later run (request budget spent, endpoint down or refusing).
    pub pending: usize,
    /// Why the run stopped early, if it did.
    pub stopped: Option<Stopped>,
    /// Simple samples.
    pub simple: usize,
    /// Complex samples annotated.
    pub annotated: usize,
    /// Complex samples dropped after every re-ask.
    pub dropped: usize,
    /// Dropped samples per scene rule their anchored action breaks under the
    /// facts of the last answer (facts that could not be made both true and
    /// consistent with the expert driver's action).
    pub anchored_conflicts: BTreeMap<String, usize>,
    /// Complex samples whose first answers passed.
    pub first_pass: usize,
    /// Expert calls per complex sample (mean).
    pub calls_per_complex_sample: Option<f64>,
    /// Expert calls per sample over all samples (mean).
    pub calls_per_sample: Option<f64>,
    /// Counts of why answers were rejected: rule ids, `format`, `truncated`, `action_changed`.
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

/// A JSON-lines output file written as it goes.
struct LinesOut {
    path: PathBuf,
    out: BufWriter<File>,
}

impl LinesOut {
    fn create(path: PathBuf) -> Result<Self, EngineError> {
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).map_err(io_err(parent))?;
        }
        let file = File::create(&path).map_err(io_err(&path))?;
        Ok(LinesOut { path, out: BufWriter::new(file) })
    }

    fn line(&mut self, text: &str) -> Result<(), EngineError> {
        self.out
            .write_all(text.as_bytes())
            .and_then(|_| self.out.write_all(b"\n"))
            .map_err(io_err(&self.path))
    }

    fn finish(mut self) -> Result<(), EngineError> {
        self.out.flush().map_err(io_err(&self.path))
    }
}

/// The files and counts of one split.
struct SplitOut {
    scenes: LinesOut,
    labels: LinesOut,
    world: LinesOut,
    seeds: HashSet<u64>,
    counts: SplitCounts,
}

const SPLITS: [&str; 3] = ["train", "val", "test"];

enum Outcome {
    Done(JournalRecord),
    /// Not finished by this run; with the reason when the run must stop.
    Pending(Option<Stopped>),
    BadInput(InputError),
}

fn annotate_sample(data: &Dataset, expert: &dyn Expert, cfg: &AnnotateConfig, i: usize) -> Outcome {
    let s = match data.read(i) {
        Ok(s) => s,
        Err(e) => return Outcome::BadInput(e),
    };
    let facts = match sample_facts(&data.dir, &cfg.engine, &s) {
        Ok(f) => f,
        Err(e) => return Outcome::BadInput(e),
    };
    let risk = facts.risk;
    if !risk.complex() {
        return Outcome::Done(JournalRecord::new(&s.scene.id, Status::Simple, false, risk, facts.reference));
    }
    let req = AnnotationRequest { id: s.scene.id.clone(), image: data.dir.join(&s.scene.image), facts };
    match annotate_complex(expert, &req, cfg.reasks, risk) {
        Ok(r) => Outcome::Done(r),
        Err(ExpertError::Input { path, message }) => {
            Outcome::BadInput(InputError::BadImage { path, message })
        }
        Err(ExpertError::EndpointDown { failures }) => {
            Outcome::Pending(Some(Stopped::EndpointDown { failures }))
        }
        Err(ExpertError::Rejected { status, body }) => {
            Outcome::Pending(Some(Stopped::Rejected { status, body }))
        }
        // Budget spent or endpoint failing for this request: a later run retries it.
        Err(_) => Outcome::Pending(None),
    }
}

/// Runs the engine over `input`, writing into `out`. `progress` is called once per finished sample.
pub fn run(
    input: &Path,
    out: &Path,
    expert: &dyn Expert,
    cfg: &AnnotateConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(Report, Audit), EngineError> {
    let (data, errors) = Dataset::open(input)?;
    for e in &errors {
        tracing::warn!("{e}");
    }
    if !data.has_world() {
        tracing::warn!(
            dir = %input.display(),
            "no world.jsonl: the reference action comes from ego_future, the split key from the id, and there is no audit"
        );
    }
    fs::create_dir_all(out).map_err(io_err(out))?;
    let (mut journal, scan) = Journal::open(&out.join("annotations.jsonl"))?;
    let todo: Vec<usize> = (0..data.len()).filter(|&i| !journal.contains(data.id(i))).collect();
    let mut report = Report {
        samples: data.len(),
        input_errors: errors.len(),
        resumed: scan.records,
        stale_records: scan.stale,
        todo: todo.len(),
        ..Report::default()
    };
    drop(errors);
    let total = todo.len();

    let (task_tx, task_rx) = crossbeam::channel::bounded::<usize>(cfg.jobs * 2);
    let (done_tx, done_rx) = crossbeam::channel::unbounded::<Outcome>();
    let stop = AtomicBool::new(false);
    let stopped: Mutex<Option<Stopped>> = Mutex::new(None);
    let (mut bad_inputs, mut pending, mut journalled) = (0usize, 0usize, 0usize);
    let data_ref = &data;
    let write_result: Result<(), EngineError> = std::thread::scope(|scope| {
        for _ in 0..cfg.jobs.max(1) {
            let (task_rx, done_tx, stop) = (task_rx.clone(), done_tx.clone(), &stop);
            scope.spawn(move || {
                for i in task_rx.iter() {
                    let outcome = if stop.load(Ordering::SeqCst) {
                        Outcome::Pending(None)
                    } else {
                        annotate_sample(data_ref, expert, cfg, i)
                    };
                    if let Outcome::Pending(Some(_)) = &outcome {
                        stop.store(true, Ordering::SeqCst);
                    }
                    if done_tx.send(outcome).is_err() {
                        return;
                    }
                }
            });
        }
        drop(done_tx);
        let stop_ref = &stop;
        let feeder = scope.spawn(move || {
            for i in todo {
                if stop_ref.load(Ordering::SeqCst) || task_tx.send(i).is_err() {
                    return;
                }
            }
        });
        let mut finished = 0usize;
        for outcome in done_rx.iter() {
            finished += 1;
            match outcome {
                Outcome::Done(r) => {
                    journal.append(&r)?;
                    journalled += usize::from(r.complex);
                }
                Outcome::Pending(reason) => {
                    if let Some(reason) = reason {
                        let mut first = stopped.lock().expect("not poisoned");
                        if first.is_none() {
                            tracing::warn!(
                                "{reason}: stopping; the samples not annotated stay pending for a later run"
                            );
                            *first = Some(reason);
                        }
                    }
                }
                Outcome::BadInput(e) => {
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
    report.expert_finished = journalled;
    report.stopped = stopped.into_inner().expect("not poisoned");

    // Counts, labels, splits and the audit, walking the index once more.
    let mut labels_out = LinesOut::create(out.join("labels.jsonl"))?;
    let mut splits: BTreeMap<&str, SplitOut> = BTreeMap::new();
    for split in SPLITS {
        let dir = out.join(split);
        splits.insert(
            split,
            SplitOut {
                scenes: LinesOut::create(dir.join("scenes.jsonl"))?,
                labels: LinesOut::create(dir.join("labels.jsonl"))?,
                world: LinesOut::create(dir.join("world.jsonl"))?,
                seeds: HashSet::new(),
                counts: SplitCounts::default(),
            },
        );
    }
    let mut auditor = Auditor::new(&cfg.engine);
    let (mut complex_calls, mut all_calls) = (0u64, 0u64);
    for i in 0..data.len() {
        let record = journal.get(data.id(i))?;
        if record.is_none() {
            pending += 1;
            if !data.has_truth(i) {
                continue;
            }
        }
        let s = match data.read(i) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!("{e}");
                continue;
            }
        };
        auditor.add(&s, record.as_ref());
        let Some(r) = record else { continue };
        all_calls += r.calls as u64;
        match r.status {
            Status::Simple => report.simple += 1,
            Status::Annotated => report.annotated += 1,
            Status::Dropped => {
                report.dropped += 1;
                for rule in &r.anchored_conflicts {
                    *report.anchored_conflicts.entry(rule.clone()).or_insert(0) += 1;
                }
            }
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
        for v in &r.violations_seen {
            *report.rule_triggers.entry(v.clone()).or_insert(0) += 1;
        }
        if r.status == Status::Dropped {
            continue;
        }
        let line = match label_line(&r) {
            Ok(line) => line,
            Err(e) => {
                tracing::warn!(id = %r.id, error = %e, "journal S-CoT does not parse; label left out");
                continue;
            }
        };
        labels_out.line(&line)?;
        let seed = s.world.as_ref().map_or_else(|| fallback_seed(&s.scene.id), |w| w.seed);
        let split = split_of(seed, &cfg.splits);
        let e = splits.get_mut(split).expect("every split has files");
        e.scenes.line(&s.scene_text)?;
        e.labels.line(&line)?;
        e.seeds.insert(seed);
        if let Some(w) = &s.world {
            // The object list travels with the split (the IDM+MOBIL baseline plans on it).
            e.world.line(&serde_json::to_string(w).expect("world line serialises"))?;
        }
        e.counts.frames += 1;
        if r.complex {
            e.counts.complex += 1;
        } else {
            e.counts.simple += 1;
        }
        let from = data.dir.join(&s.scene.image);
        let to = out.join(split).join(&s.scene.image);
        if let Err(err) = link_or_copy(&from, &to) {
            tracing::warn!(image = %from.display(), error = %err, "cannot copy image into the split");
        }
    }
    // Frames whose input failed this run are neither labelled nor pending.
    report.pending = pending.saturating_sub(bad_inputs);
    labels_out.finish()?;
    for (split, mut files) in splits {
        files.counts.seeds = files.seeds.len();
        report.splits.insert(split.to_string(), files.counts);
        files.scenes.finish()?;
        files.labels.finish()?;
        files.world.finish()?;
    }
    let complex = report.annotated + report.dropped;
    report.calls_per_complex_sample = (complex > 0).then(|| complex_calls as f64 / complex as f64);
    let labelled = complex + report.simple;
    report.calls_per_sample = (labelled > 0).then(|| all_calls as f64 / labelled as f64);
    let audit = auditor.finish();
    let write = |path: PathBuf, text: &str| fs::write(&path, text).map_err(io_err(&path));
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
pub(crate) mod tests {
    use super::*;
    use crate::expert::TemplateExpert;
    use dualpath_scot::{Lateral, Longitudinal, Signal};
    use dualpath_world::dataset::{generate_clip, DatasetWriter, GenConfig, WorldLine};
    use dualpath_world::Camera;

    /// A generated dataset folder: `scenes` scenes of two frames each.
    pub(crate) fn dataset(dir: &Path, scenes: u64) {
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

    pub(crate) fn tmp(name: &str) -> PathBuf {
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
    fn an_anchored_action_that_breaks_a_rule_under_the_priors_is_dropped_not_relabelled() {
        let keep = MetaAction::new(Lateral::Straight, Longitudinal::Keep);
        let req = AnnotationRequest {
            id: "f1".into(),
            image: PathBuf::from("x.png"),
            facts: crate::expert::tests::facts(vec![], Signal::Red, keep),
        };
        let rec = annotate_complex(&TemplateExpert, &req, 2, Risk::default()).unwrap();
        assert_eq!(rec.status, Status::Dropped);
        assert_eq!(rec.action, keep, "the action is never changed");
        assert_eq!(rec.anchored_conflicts, vec!["right_of_way".to_string()]);
        assert_eq!(rec.violations_seen, vec!["right_of_way".to_string()]);
        assert_eq!((rec.calls, rec.reasks), (2, 0), "the template has nothing to correct: no re-ask");
        assert!(rec.scot.is_none());
    }

    #[test]
    fn every_label_carries_the_expert_drivers_action_and_conflicts_are_counted() {
        let (input, out) = (tmp("anchor-in"), tmp("anchor-out"));
        dataset(&input, 30);
        let (report, _) = run(&input, &out, &TemplateExpert, &AnnotateConfig::default(), &|_, _| {}).unwrap();
        let records = open_records(&out.join("annotations.jsonl")).unwrap();
        assert!(records.iter().all(|r| r.action == r.reference));
        let dropped: usize = records.iter().filter(|r| r.status == Status::Dropped).count();
        assert_eq!(dropped, report.dropped);
        for r in records.iter().filter(|r| r.status == Status::Dropped) {
            assert!(!r.anchored_conflicts.is_empty(), "{r:?}");
        }
        let counted: usize = report.anchored_conflicts.values().sum();
        let expected: usize = records.iter().map(|r| r.anchored_conflicts.len()).sum();
        assert_eq!(counted, expected);
        let json = serde_json::to_value(&report).unwrap();
        assert!(json.get("anchored_conflicts").is_some() && json.get("revised_actions").is_none());
        for d in [input, out] {
            fs::remove_dir_all(d).unwrap();
        }
    }

    #[test]
    fn an_older_journal_with_a_revised_action_is_read_and_that_record_annotated_again() {
        let (input, out) = (tmp("old-in"), tmp("old-out"));
        dataset(&input, 6);
        let cfg = AnnotateConfig { jobs: 1, ..AnnotateConfig::default() };
        run(&input, &out, &TemplateExpert, &cfg, &|_, _| {}).unwrap();
        let text = fs::read_to_string(out.join("annotations.jsonl")).unwrap();
        let mut lines: Vec<serde_json::Value> =
            text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        let k = lines.iter().position(|v| v["status"] == "annotated").expect("an annotated sample");
        // What an older engine wrote: a `revised` flag and a relabelled action.
        let stop = serde_json::json!({"lateral": "straight", "longitudinal": "stop"});
        let go = serde_json::json!({"lateral": "straight", "longitudinal": "accelerate"});
        let other = if lines[k]["reference"] == stop { go } else { stop };
        lines[k]["action"] = other;
        for v in &mut lines {
            v["revised"] = serde_json::json!(false);
        }
        lines[k]["revised"] = serde_json::json!(true);
        let old: String = lines.iter().map(|v| format!("{v}\n")).collect();
        let out2 = tmp("old-out2");
        fs::create_dir_all(&out2).unwrap();
        fs::write(out2.join("annotations.jsonl"), old).unwrap();
        let (report, _) = run(&input, &out2, &TemplateExpert, &cfg, &|_, _| {}).unwrap();
        assert_eq!((report.resumed, report.stale_records, report.todo), (11, 1, 1));
        assert_eq!(report.simple + report.annotated + report.dropped, 12);
        for line in fs::read_to_string(out2.join("labels.jsonl")).unwrap().lines() {
            let label: serde_json::Value = serde_json::from_str(line).unwrap();
            let rec = records_from(BufReader::new(fs::File::open(out2.join("annotations.jsonl")).unwrap()))
                .into_iter()
                .rfind(|r| r.id == label["id"])
                .unwrap();
            assert_eq!(label["action"], serde_json::to_value(rec.reference).unwrap(), "{}", rec.id);
        }
        for d in [input, out, out2] {
            fs::remove_dir_all(d).unwrap();
        }
    }

    #[test]
    fn a_folder_without_world_jsonl_is_annotated_without_an_audit() {
        let (input, out) = (tmp("noworld-in"), tmp("noworld-out"));
        dataset(&input, 3);
        fs::remove_file(input.join("world.jsonl")).unwrap();
        let (report, audit) =
            run(&input, &out, &TemplateExpert, &AnnotateConfig::default(), &|_, _| {}).unwrap();
        assert_eq!((report.samples, report.input_errors), (6, 0));
        assert_eq!(report.simple + report.annotated + report.dropped, 6);
        assert_eq!((audit.audited, audit.lcs.is_some()), (0, true));
        let frames: usize = report.splits.values().map(|c| c.frames).sum();
        assert_eq!(frames, report.simple + report.annotated);
        for d in [input, out] {
            fs::remove_dir_all(d).unwrap();
        }
    }

    #[test]
    fn a_journal_torn_at_its_only_line_is_emptied_and_refilled() {
        let (input, out) = (tmp("torn-in"), tmp("torn-out"));
        dataset(&input, 2);
        fs::create_dir_all(&out).unwrap();
        fs::write(out.join("annotations.jsonl"), "{\"id\": \"f0000").unwrap();
        let (report, _) = run(&input, &out, &TemplateExpert, &AnnotateConfig::default(), &|_, _| {}).unwrap();
        assert_eq!((report.resumed, report.todo, report.pending), (0, 4, 0));
        assert_eq!(open_records(&out.join("annotations.jsonl")).unwrap().len(), 4);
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
