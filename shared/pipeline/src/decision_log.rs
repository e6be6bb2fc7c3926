//! `<out>/decisions.jsonl`: one line per decision, each written whole.
//!
//! A decision is what the vehicle acts on; its log line is the record of it. So the log
//! never takes the planner down with it, and never leaves half a line:
//!
//! * A line is written with one `write_all` from a known end of file; if the write fails
//!   part way (a full disk) the file is cut back to that end, so a reader never sees a
//!   partial line.
//! * Under [`OnLogError::Count`] (`dualpath serve`) a failed write is counted as a lost line
//!   and the planner goes on: the decision is still published to the clients. The next line
//!   tries again, so the log resumes once there is space. A log file that was deleted, or
//!   whose folder was (its link count is 0), is noticed at the next line and created anew.
//! * Under [`OnLogError::Fail`] (`dualpath run`) the first failed or deleted write ends the
//!   run with the error: a replay's log is its result.
//! * A serving run that starts where an earlier one wrote keeps the earlier log: it is moved
//!   to `decisions.<n>.jsonl` (with its `summary.json` as `summary.<n>.json`), `n` one above
//!   the highest there, and a last line cut by a crash is removed and reported.

use std::fs::File;
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use dualpath_qwen3vl::file::create_output;
use serde::Serialize;

use crate::PipelineError;

/// The log's file name in the output folder.
pub const DECISIONS_FILE: &str = "decisions.jsonl";

/// What a failed write of a line does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnLogError {
    /// Ends the run with the error (a replay).
    Fail,
    /// Counts the line as lost and goes on; the next line tries again (a serving run).
    Count,
}

/// How the log fared, for `summary.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DecisionLogSummary {
    /// Lines written.
    pub written: u64,
    /// Lines that could not be written (a full disk, a deleted folder): their decisions were
    /// published but are not in the log.
    pub lost: u64,
    /// Times the file was created anew after it or its folder was deleted.
    pub reopened: u64,
    /// The last write error, if any line was lost.
    pub last_error: Option<String>,
    /// Where the earlier run's log was moved to, when this run started on one.
    pub earlier_log: Option<PathBuf>,
    /// Bytes of a cut last line removed from the earlier log.
    pub earlier_cut_bytes: u64,
}

/// The open decision log (see the module docs).
#[derive(Debug)]
pub struct DecisionLog {
    path: PathBuf,
    policy: OnLogError,
    /// `None` while the file cannot be created (its folder is gone).
    file: Option<File>,
    /// Bytes of whole lines in the file: where the next line starts.
    len: u64,
    summary: DecisionLogSummary,
}

impl DecisionLog {
    /// A new, empty log in `out` (created if needed); an earlier `decisions.jsonl` there is
    /// replaced under [`OnLogError::Fail`] and moved aside under [`OnLogError::Count`].
    pub fn create(out: &Path, policy: OnLogError) -> Result<DecisionLog, PipelineError> {
        std::fs::create_dir_all(out).map_err(PipelineError::os("cannot create", out))?;
        let path = out.join(DECISIONS_FILE);
        let mut summary = DecisionLogSummary::default();
        if policy == OnLogError::Count {
            if let Some((moved, cut)) = keep_earlier(out)? {
                if cut > 0 {
                    tracing::warn!(path = %moved.display(), bytes = cut, "the earlier log's last line was cut; removed");
                }
                tracing::info!(path = %moved.display(), "the earlier run's decision log is kept");
                summary.earlier_log = Some(moved);
                summary.earlier_cut_bytes = cut;
            }
        }
        let file = create_output(&path).map_err(PipelineError::os("cannot create", &path))?;
        Ok(DecisionLog { path, policy, file: Some(file), len: 0, summary })
    }

    /// The log's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// How the log fared so far.
    pub fn summary(&self) -> &DecisionLogSummary {
        &self.summary
    }

    /// Writes `line` (one JSON object, without its newline) whole, or not at all.
    pub fn write_line(&mut self, line: &str) -> Result<(), PipelineError> {
        let result = self.try_write(line);
        match (result, self.policy) {
            (Ok(()), _) => {
                self.summary.written += 1;
                Ok(())
            }
            (Err(e), OnLogError::Fail) => Err(e),
            (Err(e), OnLogError::Count) => {
                if self.summary.lost == 0 {
                    tracing::error!(error = %e, "decision log: a line is lost; decisions are still published");
                }
                self.summary.lost += 1;
                self.summary.last_error = Some(e.to_string());
                Ok(())
            }
        }
    }

    fn try_write(&mut self, line: &str) -> Result<(), PipelineError> {
        if self.deleted() {
            if self.policy == OnLogError::Fail {
                return Err(PipelineError::Run(format!(
                    "{} was deleted (or its folder) while the run wrote it",
                    self.path.display()
                )));
            }
            self.reopen()?;
        }
        let file = self.file.as_mut().expect("reopen leaves a file or fails");
        let mut text = String::with_capacity(line.len() + 1);
        text.push_str(line);
        text.push('\n');
        match file.write_all(text.as_bytes()).and_then(|()| file.flush()) {
            Ok(()) => {
                self.len += text.len() as u64;
                Ok(())
            }
            Err(e) => {
                // Cut what part of the line got out, so the file ends with a whole line.
                let _ = file.set_len(self.len).and_then(|()| file.seek(SeekFrom::Start(self.len)).map(drop));
                Err(PipelineError::Os { what: format!("cannot write {}", self.path.display()), error: e })
            }
        }
    }

    /// Whether the file is gone: never opened, or unlinked (itself or with its folder).
    fn deleted(&self) -> bool {
        match &self.file {
            None => true,
            Some(f) => f.metadata().map(|m| m.nlink() == 0).unwrap_or(true),
        }
    }

    /// Creates the folder and the file anew (a serving run whose log was deleted).
    fn reopen(&mut self) -> Result<(), PipelineError> {
        self.file = None;
        let out = self.path.parent().unwrap_or(Path::new("."));
        std::fs::create_dir_all(out).map_err(PipelineError::os("cannot create", out))?;
        let file = create_output(&self.path).map_err(PipelineError::os("cannot create", &self.path))?;
        tracing::warn!(path = %self.path.display(), "the decision log was deleted; writing a new one");
        self.file = Some(file);
        self.len = 0;
        self.summary.reopened += 1;
        Ok(())
    }

    /// A log over `file` (tests: a file that fails the way a full disk does).
    #[cfg(test)]
    fn over(file: File, path: PathBuf, policy: OnLogError) -> DecisionLog {
        DecisionLog { path, policy, file: Some(file), len: 0, summary: DecisionLogSummary::default() }
    }
}

/// Moves an earlier `decisions.jsonl` of `out` (and its `summary.json`) to the next free
/// `decisions.<n>.jsonl` (`summary.<n>.json`), cutting a partial last line; returns where it
/// went and the bytes cut, or `None` when there is no earlier log (or it is empty).
fn keep_earlier(out: &Path) -> Result<Option<(PathBuf, u64)>, PipelineError> {
    let path = out.join(DECISIONS_FILE);
    let meta = match std::fs::symlink_metadata(&path) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(PipelineError::os("cannot read", &path)(e)),
    };
    if !meta.is_file() {
        return Err(PipelineError::Run(format!(
            "{} is not a regular file; remove it or serve into another --out",
            path.display()
        )));
    }
    if meta.len() == 0 {
        return Ok(None);
    }
    let cut = cut_partial_line(&path)?;
    let n = next_free(out)?;
    let moved = out.join(format!("decisions.{n}.jsonl"));
    std::fs::rename(&path, &moved).map_err(PipelineError::os("cannot keep", &path))?;
    let summary = out.join("summary.json");
    if summary.is_file() {
        let to = out.join(format!("summary.{n}.json"));
        std::fs::rename(&summary, &to).map_err(PipelineError::os("cannot keep", &summary))?;
    }
    Ok(Some((moved, cut)))
}

/// Cuts the bytes after the last newline of `path` (a line a crash left half written);
/// returns how many.
fn cut_partial_line(path: &Path) -> Result<u64, PipelineError> {
    let io = |what: &'static str| PipelineError::os(what, path);
    let mut f = std::fs::OpenOptions::new().read(true).write(true).open(path).map_err(io("cannot open"))?;
    let len = f.metadata().map_err(io("cannot read"))?.len();
    // From the end, a block at a time: an earlier log can be hours long, and only its last
    // line can be cut.
    let mut buf = vec![0u8; 64 << 10];
    let mut end = len;
    let mut whole = 0;
    while end > 0 {
        let start = end.saturating_sub(buf.len() as u64);
        let block = &mut buf[..(end - start) as usize];
        f.seek(SeekFrom::Start(start)).and_then(|_| f.read_exact(block)).map_err(io("cannot read"))?;
        if let Some(i) = block.iter().rposition(|&b| b == b'\n') {
            whole = start + i as u64 + 1;
            break;
        }
        end = start;
    }
    if whole < len {
        f.set_len(whole).map_err(io("cannot cut"))?;
    }
    Ok(len - whole)
}

/// One above the highest `n` of the `decisions.<n>.jsonl` in `out` (1 when there is none).
fn next_free(out: &Path) -> Result<u64, PipelineError> {
    let mut top = 0;
    for entry in std::fs::read_dir(out).map_err(PipelineError::os("cannot list", out))? {
        let name = entry.map_err(PipelineError::os("cannot list", out))?.file_name();
        let name = name.to_string_lossy();
        if let Some(n) = name.strip_prefix("decisions.").and_then(|r| r.strip_suffix(".jsonl")) {
            top = top.max(n.parse::<u64>().unwrap_or(0));
        }
    }
    Ok(top + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lines(path: &Path) -> Vec<String> {
        std::fs::read_to_string(path).unwrap().lines().map(str::to_string).collect()
    }

    #[test]
    fn a_serving_run_keeps_the_earlier_log_and_cuts_its_half_line() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        std::fs::write(out.join(DECISIONS_FILE), "{\"a\":1}\n{\"a\":2}\n{\"a\":").unwrap();
        std::fs::write(out.join("summary.json"), "{}").unwrap();
        let mut log = DecisionLog::create(out, OnLogError::Count).unwrap();
        log.write_line("{\"b\":1}").unwrap();
        assert_eq!(lines(&out.join("decisions.1.jsonl")), ["{\"a\":1}", "{\"a\":2}"]);
        assert!(out.join("summary.1.json").is_file());
        assert_eq!(lines(&out.join(DECISIONS_FILE)), ["{\"b\":1}"]);
        assert_eq!(log.summary().earlier_log.as_deref(), Some(out.join("decisions.1.jsonl").as_path()));
        assert_eq!(log.summary().earlier_cut_bytes, 5);
        // A third start keeps both earlier logs.
        drop(log);
        let _log = DecisionLog::create(out, OnLogError::Count).unwrap();
        assert_eq!(lines(&out.join("decisions.2.jsonl")), ["{\"b\":1}"]);
        assert_eq!(lines(&out.join("decisions.1.jsonl")).len(), 2);
    }

    #[test]
    fn a_replay_replaces_its_log() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(DECISIONS_FILE), "{\"a\":1}\n").unwrap();
        let mut log = DecisionLog::create(dir.path(), OnLogError::Fail).unwrap();
        log.write_line("{\"b\":1}").unwrap();
        assert_eq!(lines(&dir.path().join(DECISIONS_FILE)), ["{\"b\":1}"]);
        assert!(!dir.path().join("decisions.1.jsonl").exists());
    }

    #[test]
    fn a_full_disk_loses_lines_whole_and_counts_them() {
        // /dev/full fails every write with ENOSPC, as a full disk does.
        let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
        let mut log = DecisionLog::over(full, PathBuf::from("/dev/full"), OnLogError::Count);
        for _ in 0..3 {
            log.write_line("{\"x\":1}").unwrap();
        }
        assert_eq!((log.summary().written, log.summary().lost), (0, 3));
        assert!(
            log.summary().last_error.as_deref().unwrap().contains("No space left"),
            "{:?}",
            log.summary()
        );
        let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
        let mut log = DecisionLog::over(full, PathBuf::from("/dev/full"), OnLogError::Fail);
        assert!(log.write_line("{\"x\":1}").unwrap_err().to_string().contains("cannot write /dev/full"));
    }

    #[test]
    fn a_deleted_folder_is_noticed_at_the_next_line() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let mut log = DecisionLog::create(&out, OnLogError::Count).unwrap();
        log.write_line("{\"n\":1}").unwrap();
        std::fs::remove_dir_all(&out).unwrap();
        log.write_line("{\"n\":2}").unwrap();
        assert_eq!(lines(&out.join(DECISIONS_FILE)), ["{\"n\":2}"]);
        assert_eq!((log.summary().written, log.summary().lost, log.summary().reopened), (2, 0, 1));

        let mut log = DecisionLog::create(&out, OnLogError::Fail).unwrap();
        log.write_line("{\"n\":1}").unwrap();
        std::fs::remove_file(out.join(DECISIONS_FILE)).unwrap();
        let e = log.write_line("{\"n\":2}").unwrap_err().to_string();
        assert!(e.contains("was deleted"), "{e}");
    }
}
