//! `dualpath annotate`: runs the data engine over a dataset folder
//! (docs/dataengine.md): facts, complexity labels, action-anchored S-CoT
//! annotation, splits by scene seed, report and audit.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use dualpath_dataengine::engine::{run as run_engine, AnnotateConfig, SplitConfig};
use dualpath_dataengine::{
    ChatClient, ChatConfig, EngineConfig, Expert, OpenAiExpert, RequestBudget, TemplateExpert,
};

/// Which expert writes the S-CoT.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExpertKind {
    /// The deterministic template expert.
    Template,
    /// An OpenAI-compatible chat endpoint (e.g. vLLM serving Qwen3-VL-235B).
    Openai,
}

/// Arguments of `dualpath annotate`.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  dualpath annotate --in data/ --expert template --out annotated/\n  dualpath annotate --in data/ --expert openai --endpoint http://localhost:8000/v1 --budget 5000 --out annotated/"
)]
pub struct Args {
    /// Dataset folder written by `dualpath datagen` (or converted perception outputs).
    #[arg(long = "in")]
    pub input: PathBuf,
    /// Output folder: train/ val/ test/, labels.jsonl, annotations.jsonl (the resumable journal), report.json, audit.json.
    #[arg(long)]
    pub out: PathBuf,
    /// The expert.
    #[arg(long, value_enum, default_value = "template")]
    pub expert: ExpertKind,
    /// Chat endpoint base URL for `--expert openai` (plain http), e.g. http://127.0.0.1:8000/v1.
    #[arg(long)]
    pub endpoint: Option<String>,
    /// Model name sent to the endpoint.
    #[arg(long, default_value = "Qwen/Qwen3-VL-235B-A22B-Instruct")]
    pub model: String,
    /// Name of an environment variable holding a bearer token for the endpoint.
    #[arg(long)]
    pub api_key_env: Option<String>,
    /// Re-asks of a failing annotation before it is dropped.
    #[arg(long, default_value_t = 2)]
    pub reasks: u32,
    /// Concurrent expert workers.
    #[arg(long, default_value_t = 4)]
    pub jobs: usize,
    /// Most HTTP requests this run may send (openai expert); samples left over stay pending for a later run.
    #[arg(long)]
    pub budget: Option<u64>,
    /// Per-request timeout in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub timeout_s: f64,
    /// Retries of a failed HTTP request.
    #[arg(long, default_value_t = 3)]
    pub retries: u32,
    /// First retry backoff in milliseconds (doubles per retry).
    #[arg(long, default_value_t = 500)]
    pub backoff_ms: u64,
    /// Consecutive connection failures (refused, reset, timed out) after which the run
    /// stops and leaves the rest pending; 0 never stops.
    #[arg(long, default_value_t = 5)]
    pub breaker: u32,
    /// Send each answer's shape as vLLM's `structured_outputs` regex (built from the S-CoT
    /// vocabularies), so format failures cost no re-ask. A server that ignores the field
    /// is unaffected; one that rejects it gets the requests without it.
    #[arg(long)]
    pub structured_outputs: bool,
    /// `max_tokens` of each answer; an answer that stops there counts as truncated.
    #[arg(long, default_value_t = 512)]
    pub max_tokens: u32,
    /// Share of scene seeds in train.
    #[arg(long, default_value_t = 0.8)]
    pub train: f64,
    /// Share of scene seeds in val (the rest is test).
    #[arg(long, default_value_t = 0.1)]
    pub val: f64,
    /// Hide the progress bar.
    #[arg(long)]
    pub no_progress: bool,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.train) && (0.0..=1.0).contains(&args.val) && args.train + args.val <= 1.0,
        "--train and --val must be shares in [0, 1] summing to at most 1"
    );
    anyhow::ensure!(args.timeout_s > 0.0, "--timeout-s must be positive");
    anyhow::ensure!(args.jobs >= 1, "--jobs must be at least 1");
    let cfg = AnnotateConfig {
        engine: EngineConfig::default(),
        reasks: args.reasks,
        jobs: args.jobs,
        splits: SplitConfig { train: args.train, val: args.val },
    };
    let template = TemplateExpert;
    let mut openai: Option<OpenAiExpert> = None;
    let expert: &dyn Expert = match args.expert {
        ExpertKind::Template => &template,
        ExpertKind::Openai => {
            let endpoint = args.endpoint.clone().context("--expert openai needs --endpoint URL")?;
            anyhow::ensure!(
                endpoint.starts_with("http://"),
                "--endpoint must be a plain http:// URL (no TLS stack is linked), got {endpoint}"
            );
            anyhow::ensure!(args.max_tokens >= 1, "--max-tokens must be at least 1");
            let mut chat = ChatConfig::new(endpoint);
            chat.model = args.model.clone();
            chat.timeout = Duration::from_secs_f64(args.timeout_s);
            chat.max_retries = args.retries;
            chat.backoff = Duration::from_millis(args.backoff_ms);
            chat.breaker = args.breaker;
            chat.structured_outputs = args.structured_outputs;
            chat.max_tokens = args.max_tokens;
            if let Some(var) = &args.api_key_env {
                chat.api_key = Some(
                    std::env::var(var).with_context(|| format!("environment variable {var} is not set"))?,
                );
            }
            let budget = RequestBudget::new(args.budget.unwrap_or(u64::MAX));
            &*openai.insert(OpenAiExpert { client: ChatClient::new(chat, Arc::clone(&budget)) })
        }
    };
    let bar = super::progress_bar(0, "samples", args.no_progress);
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let started = std::time::Instant::now();
    let (report, audit) = run_engine(&args.input, &args.out, expert, &cfg, &progress)
        .with_context(|| format!("annotating {}", args.input.display()))?;
    bar.finish_and_clear();
    if let Some(openai) = &openai {
        let s = &openai.client.stats;
        let n = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
        eprintln!(
            "annotate: http requests {}, retries {}, failed calls {}, truncated answers {}",
            n(&s.requests),
            n(&s.retries),
            n(&s.failures),
            n(&s.truncated)
        );
    }
    eprintln!(
        "annotate: {} samples ({} resumed, {} pending, {} input errors): {} simple, {} annotated, {} dropped, {:.2} calls/complex sample, in {:.1} s -> {}",
        report.samples,
        report.resumed,
        report.pending,
        report.input_errors,
        report.simple,
        report.annotated,
        report.dropped,
        report.calls_per_complex_sample.unwrap_or(0.0),
        started.elapsed().as_secs_f64(),
        args.out.display()
    );
    println!("{}", serde_json::json!({"report": report, "audit": audit}));
    // An unfinished run is a failure the caller must see; the journal keeps what was done.
    if let Some(stopped) = &report.stopped {
        anyhow::bail!("stopped early: {stopped}; {} samples pending for a later run", report.pending);
    }
    if report.pending > 0 && report.expert_finished == 0 {
        anyhow::bail!(
            "the expert finished no sample: all {} complex samples are pending (request budget spent or endpoint failing; see the warnings)",
            report.pending
        );
    }
    Ok(ExitCode::SUCCESS)
}
