//! A client for an OpenAI-compatible chat-completions endpoint (how vLLM serves
//! Qwen3-VL-235B), as an [`Expert`].
//!
//! Each call sends the image (a base64 data URL) and the structured facts in
//! one multimodal user message. Transport failures (connection errors,
//! timeouts, HTTP 429 and 5xx, a body that is not the chat-completions JSON)
//! are retried with exponential backoff; every HTTP attempt takes one unit of
//! the shared [`RequestBudget`]. Plain `http://` only: the endpoint is a local
//! or cluster-internal server (no TLS stack is linked).

use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use base64::Engine as _;
use serde::Serialize;
use serde_json::{json, Value};

use dualpath_scot::{
    parse_output, Certainty, CurrentLane, Distance, Lateral, Lighting, Longitudinal, MetaAction, Motion,
    ObjectClass, Output, Region, Route, SideLane, Signal, Verb, Visibility, Weather, Zone,
};

use crate::expert::{facts_prompt, AnnotationRequest, Expert, ExpertError, Feedback};

/// Requests left to spend, shared by every worker.
#[derive(Debug)]
pub struct RequestBudget(AtomicI64);

impl RequestBudget {
    /// A budget of `n` HTTP requests.
    pub fn new(n: u64) -> Arc<Self> {
        Arc::new(RequestBudget(AtomicI64::new(n.min(i64::MAX as u64) as i64)))
    }

    /// Takes one request; false when none is left.
    pub fn take(&self) -> bool {
        self.0.fetch_sub(1, Ordering::SeqCst) > 0
    }

    /// Requests left.
    pub fn left(&self) -> u64 {
        self.0.load(Ordering::SeqCst).max(0) as u64
    }
}

/// Counters of the HTTP traffic.
#[derive(Debug, Default, Serialize)]
pub struct HttpStats {
    /// HTTP requests sent.
    pub requests: AtomicU64,
    /// Requests that were retries of a failed one.
    pub retries: AtomicU64,
    /// Calls that failed after every retry.
    pub failures: AtomicU64,
}

/// Client settings.
#[derive(Debug, Clone)]
pub struct ChatConfig {
    /// Base URL (`http://host:8000/v1`) or the full `.../chat/completions` URL.
    pub endpoint: String,
    /// Model name sent in the request.
    pub model: String,
    /// Bearer token, if the server wants one.
    pub api_key: Option<String>,
    /// Whole-request timeout.
    pub timeout: Duration,
    /// Retries after the first attempt.
    pub max_retries: u32,
    /// First backoff; doubles per retry, capped at 8 s.
    pub backoff: Duration,
    /// `max_tokens` of each answer.
    pub max_tokens: u32,
}

impl ChatConfig {
    /// Defaults for `endpoint`: model `Qwen/Qwen3-VL-235B-A22B-Instruct`, 60 s timeout, 3 retries from 0.5 s.
    pub fn new(endpoint: impl Into<String>) -> Self {
        ChatConfig {
            endpoint: endpoint.into(),
            model: "Qwen/Qwen3-VL-235B-A22B-Instruct".into(),
            api_key: None,
            timeout: Duration::from_secs(60),
            max_retries: 3,
            backoff: Duration::from_millis(500),
            max_tokens: 512,
        }
    }

    fn url(&self) -> String {
        let e = self.endpoint.trim_end_matches('/');
        if e.ends_with("/chat/completions") {
            e.to_string()
        } else {
            format!("{e}/chat/completions")
        }
    }
}

/// A blocking chat-completions client.
pub struct ChatClient {
    cfg: ChatConfig,
    agent: ureq::Agent,
    budget: Arc<RequestBudget>,
    /// Traffic counters.
    pub stats: HttpStats,
}

enum Attempt {
    Retry(String),
    Fatal(String),
}

impl ChatClient {
    /// A client spending from `budget`.
    pub fn new(cfg: ChatConfig, budget: Arc<RequestBudget>) -> Self {
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(cfg.timeout))
            .http_status_as_error(false)
            .build()
            .into();
        ChatClient { cfg, agent, budget, stats: HttpStats::default() }
    }

    fn attempt(&self, body: &Value) -> Result<String, Attempt> {
        let mut req = self.agent.post(&self.cfg.url()).header("Content-Type", "application/json");
        if let Some(key) = &self.cfg.api_key {
            req = req.header("Authorization", &format!("Bearer {key}"));
        }
        let mut resp = req.send_json(body).map_err(|e| Attempt::Retry(format!("transport: {e}")))?;
        let status = resp.status().as_u16();
        let text =
            resp.body_mut().read_to_string().map_err(|e| Attempt::Retry(format!("reading body: {e}")))?;
        if status == 429 || status >= 500 {
            return Err(Attempt::Retry(format!("HTTP {status}")));
        }
        if status != 200 {
            return Err(Attempt::Fatal(format!(
                "HTTP {status}: {}",
                text.chars().take(200).collect::<String>()
            )));
        }
        let v: Value =
            serde_json::from_str(&text).map_err(|e| Attempt::Retry(format!("malformed JSON: {e}")))?;
        v.pointer("/choices/0/message/content")
            .and_then(Value::as_str)
            .map(str::to_string)
            .ok_or_else(|| Attempt::Retry("response has no choices[0].message.content".into()))
    }

    /// Sends one chat request (with retries) and returns the answer text.
    pub fn chat(&self, messages: Value) -> Result<String, ExpertError> {
        let body = json!({"model": self.cfg.model, "messages": messages, "temperature": 0.0, "max_tokens": self.cfg.max_tokens});
        let mut last = String::new();
        let mut attempts = 0;
        for k in 0..=self.cfg.max_retries {
            if !self.budget.take() {
                return Err(ExpertError::BudgetExhausted);
            }
            if k > 0 {
                self.stats.retries.fetch_add(1, Ordering::Relaxed);
                let wait = self.cfg.backoff.saturating_mul(1 << (k - 1).min(5)).min(Duration::from_secs(8));
                std::thread::sleep(wait);
            }
            self.stats.requests.fetch_add(1, Ordering::Relaxed);
            attempts += 1;
            match self.attempt(&body) {
                Ok(text) => return Ok(text),
                Err(Attempt::Retry(why)) => {
                    tracing::debug!(attempt = k, %why, "chat request failed, retrying");
                    last = why;
                }
                Err(Attempt::Fatal(why)) => {
                    last = why;
                    break;
                }
            }
        }
        self.stats.failures.fetch_add(1, Ordering::Relaxed);
        Err(ExpertError::Transport { attempts, last })
    }
}

fn names<T: Copy>(all: &[T], name: impl Fn(T) -> &'static str) -> String {
    all.iter().map(|v| name(*v)).collect::<Vec<_>>().join("|")
}

/// The system prompt: the S-CoT v1 format with every vocabulary, built from the
/// `dualpath-scot` enums so it cannot drift from the parser.
pub fn system_prompt() -> String {
    format!(
        "You are an expert driving annotator. You write structured chain-of-thought (S-CoT) for a front-camera image.\n\
         The S-CoT lines are, in this order:\n\
         environment: weather=<{w}>; lighting=<{l}>; visibility=<{v}>; signal=<{s}>; zone=<{z}>\n\
         critical_objects: none, or up to 8 items separated by '; ': <{c}>(region=<{r}>, distance=<{d}>, motion=<{m}>, certainty=<{ce}>)\n\
         lanes: left=<{side}>; current=<{cur}>; right=<{side}>; route=<{route}>\n\
         intention: one or two verbs from {verbs} (at most one lateral and one longitudinal), separated by ', '\n\
         reasoning: one line, at most 300 characters\n\
         action: lateral=<{lat}>; longitudinal=<{lon}>\n\
         Use `uncertain` or `conditional` where the evidence is ambiguous. The action must respect the traffic rules: \
         stop for red lights and stop signs, slow down or stop for anything immediate on the path and for pedestrians or cyclists on the path, \
         never accelerate towards a near leading vehicle or under ambiguity, change lanes only into available or conditional lanes.",
        w = names(Weather::ALL, Weather::as_str),
        l = names(Lighting::ALL, Lighting::as_str),
        v = names(Visibility::ALL, Visibility::as_str),
        s = names(Signal::ALL, Signal::as_str),
        z = names(Zone::ALL, Zone::as_str),
        c = names(ObjectClass::ALL, ObjectClass::as_str),
        r = names(Region::ALL, Region::as_str),
        d = names(Distance::ALL, Distance::as_str),
        m = names(Motion::ALL, Motion::as_str),
        ce = names(Certainty::ALL, Certainty::as_str),
        side = names(SideLane::ALL, SideLane::as_str),
        cur = names(CurrentLane::ALL, CurrentLane::as_str),
        route = names(Route::ALL, Route::as_str),
        verbs = names(Verb::ALL, Verb::as_str),
        lat = names(Lateral::ALL, Lateral::as_str),
        lon = names(Longitudinal::ALL, Longitudinal::as_str),
    )
}

/// The OpenAI-compatible expert.
pub struct OpenAiExpert {
    /// The client (its stats are reported).
    pub client: ChatClient,
}

impl OpenAiExpert {
    fn image_part(req: &AnnotationRequest) -> Result<Value, ExpertError> {
        let bytes = std::fs::read(&req.image)
            .map_err(|e| ExpertError::BadAnswer(format!("cannot read image {}: {e}", req.image.display())))?;
        let mime = match req.image.extension().and_then(|e| e.to_str()) {
            Some("jpg") | Some("jpeg") => "image/jpeg",
            _ => "image/png",
        };
        let b64 = base64::engine::general_purpose::STANDARD.encode(bytes);
        Ok(json!({"type": "image_url", "image_url": {"url": format!("data:{mime};base64,{b64}")}}))
    }

    fn ask(&self, req: &AnnotationRequest, instruction: String) -> Result<String, ExpertError> {
        let text = format!("{}\n{instruction}", facts_prompt(&req.facts));
        let messages = json!([
            {"role": "system", "content": system_prompt()},
            {"role": "user", "content": [Self::image_part(req)?, {"type": "text", "text": text}]}
        ]);
        self.client.chat(messages)
    }
}

impl Expert for OpenAiExpert {
    fn name(&self) -> &str {
        "openai"
    }

    fn choose_action(&self, req: &AnnotationRequest) -> Result<MetaAction, ExpertError> {
        let answer = self.ask(
            req,
            "Step 1: decide the meta-action first. Answer with exactly one line:\naction: lateral=<straight|left|right>; longitudinal=<keep|accelerate|decelerate|stop>".into(),
        )?;
        let line = answer
            .lines()
            .map(str::trim)
            .find(|l| l.starts_with("action"))
            .ok_or_else(|| ExpertError::BadAnswer("no action line".into()))?;
        match parse_output(line) {
            Ok(Output::Fast(a)) => Ok(a),
            Ok(Output::Slow(_)) => Err(ExpertError::BadAnswer("expected one action line".into())),
            Err(e) => Err(ExpertError::BadAnswer(format!("action line: {e}"))),
        }
    }

    fn rationale(
        &self,
        req: &AnnotationRequest,
        action: MetaAction,
        feedback: Option<&Feedback>,
    ) -> Result<String, ExpertError> {
        let mut instruction = format!(
            "Step 2: the meta-action is fixed: `{action}`. Write the rationale conditioned on it: exactly the five lines environment, critical_objects, lanes, intention, reasoning, in that order. Do not write the action line."
        );
        match feedback {
            Some(Feedback::Format(why)) => instruction.push_str(&format!("\nYour previous answer did not parse: {why}. Follow the format exactly.")),
            Some(Feedback::Violations(rules)) => instruction.push_str(&format!(
                "\nYour previous answer broke these rules: {}. Correct the facts if they were wrong; if the fixed action itself breaks a rule given correct facts, end with a corrected action line.",
                rules.join(", ")
            )),
            None => {}
        }
        self.ask(req, instruction)
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;
    use std::io::{BufRead, BufReader, Read, Write};
    use std::net::TcpListener;
    use std::sync::{Arc, Mutex};
    use std::time::Duration;

    use dualpath_scot::{Lateral, Longitudinal, MetaAction, Signal};

    use super::*;
    use crate::engine::{annotate_complex, Status};
    use crate::expert::tests::facts;

    /// What the test server answers to the next request.
    enum Reply {
        Status(u16),
        Malformed,
        Content(&'static str),
        SleepThen(u64, &'static str),
    }

    /// A chat-completions server on a free port answering from a script; it
    /// records every request body.
    fn server(script: Vec<Reply>) -> (String, Arc<Mutex<Vec<String>>>) {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}/v1", listener.local_addr().unwrap());
        let seen = Arc::new(Mutex::new(Vec::new()));
        let seen2 = Arc::clone(&seen);
        let script: Arc<Mutex<VecDeque<Reply>>> = Arc::new(Mutex::new(script.into()));
        std::thread::spawn(move || {
            for stream in listener.incoming() {
                let Ok(mut stream) = stream else { return };
                let (script, seen2) = (Arc::clone(&script), Arc::clone(&seen2));
                // One thread per connection: a slow reply must not hold up the retry behind it.
                std::thread::spawn(move || {
                    let mut reader = BufReader::new(stream.try_clone().unwrap());
                    let mut length = 0usize;
                    let mut line = String::new();
                    let mut request_line = String::new();
                    reader.read_line(&mut request_line).unwrap();
                    loop {
                        line.clear();
                        if reader.read_line(&mut line).unwrap() == 0 || line == "\r\n" {
                            break;
                        }
                        if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                            length = v.trim().parse().unwrap();
                        }
                    }
                    let mut body = vec![0u8; length];
                    reader.read_exact(&mut body).unwrap();
                    assert!(request_line.starts_with("POST /v1/chat/completions"), "{request_line}");
                    seen2.lock().unwrap().push(String::from_utf8(body).unwrap());
                    let Some(reply) = script.lock().unwrap().pop_front() else { return };
                    let (status, text) = match reply {
                        Reply::Status(code) => (code, "{\"error\": \"boom\"}".to_string()),
                        Reply::Malformed => (200, "{\"choices\": [".to_string()),
                        Reply::Content(c) => (
                            200,
                            json!({"choices": [{"message": {"role": "assistant", "content": c}}]})
                                .to_string(),
                        ),
                        Reply::SleepThen(ms, c) => {
                            std::thread::sleep(Duration::from_millis(ms));
                            (
                                200,
                                json!({"choices": [{"message": {"role": "assistant", "content": c}}]})
                                    .to_string(),
                            )
                        }
                    };
                    let _ = write!(stream, "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{text}", text.len());
                });
            }
        });
        (url, seen)
    }

    fn expert(url: &str, budget: u64, timeout_ms: u64) -> OpenAiExpert {
        let mut cfg = ChatConfig::new(url);
        cfg.backoff = Duration::from_millis(1);
        cfg.timeout = Duration::from_millis(timeout_ms);
        OpenAiExpert { client: ChatClient::new(cfg, RequestBudget::new(budget)) }
    }

    fn request(signal: Signal) -> AnnotationRequest {
        let image = std::env::temp_dir().join(format!("dualpath-openai-test-{}.png", std::process::id()));
        std::fs::write(&image, b"\x89PNG fake bytes").unwrap();
        AnnotationRequest {
            id: "f7".into(),
            image,
            facts: facts(vec![], signal, MetaAction::new(Lateral::Straight, Longitudinal::Stop)),
        }
    }

    const RED_KEEP: &str = "environment: weather=clear; lighting=day; visibility=good; signal=red; zone=none\ncritical_objects: none\nlanes: left=none; current=free; right=none; route=keep\nintention: keep_lane, keep_speed\nreasoning: The road is clear.";
    const RED_STOP: &str = "environment: weather=clear; lighting=day; visibility=good; signal=red; zone=none\ncritical_objects: none\nlanes: left=none; current=free; right=none; route=keep\nintention: keep_lane, stop\nreasoning: The light is red, so we stop at the line.\naction: lateral=straight; longitudinal=stop";

    #[test]
    fn retries_transport_failures_and_reasks_rule_violations() {
        let (url, seen) = server(vec![
            Reply::Status(500),
            Reply::Malformed,
            Reply::Content("action: lateral=straight; longitudinal=keep"),
            Reply::Content(RED_KEEP),
            Reply::Content(RED_STOP),
        ]);
        let e = expert(&url, 100, 5_000);
        let rec = annotate_complex(&e, &request(Signal::Red), 2, Default::default()).expect("not pending");
        assert_eq!(rec.status, Status::Annotated);
        assert_eq!((rec.calls, rec.reasks), (3, 1));
        assert!(rec.revised && !rec.first_pass);
        assert_eq!(rec.violations_seen, vec!["right_of_way".to_string()]);
        assert!(rec.scot.as_deref().unwrap().ends_with("action: lateral=straight; longitudinal=stop"));
        assert_eq!(e.client.stats.requests.load(Ordering::SeqCst), 5);
        assert_eq!(e.client.stats.retries.load(Ordering::SeqCst), 2);
        let bodies = seen.lock().unwrap();
        assert!(bodies[0].contains("data:image/png;base64,"), "the image is sent");
        assert!(bodies[0].contains("navigation command"), "the facts are sent");
        assert!(bodies[4].contains("right_of_way"), "the re-ask names the broken rule");
        assert!(bodies[3].contains("is fixed"), "the rationale is asked for the anchored action");
    }

    #[test]
    fn a_timed_out_request_is_retried() {
        let (url, _) = server(vec![
            Reply::SleepThen(800, "action: lateral=straight; longitudinal=stop"),
            Reply::Content("action: lateral=left; longitudinal=keep"),
        ]);
        let e = expert(&url, 100, 250);
        let a = e.choose_action(&request(Signal::None)).unwrap();
        assert_eq!(a, MetaAction::new(Lateral::Left, Longitudinal::Keep));
        assert_eq!(e.client.stats.retries.load(Ordering::SeqCst), 1);
    }

    #[test]
    fn the_budget_stops_a_sample_without_dropping_it() {
        let (url, seen) = server(vec![Reply::Status(503), Reply::Status(503), Reply::Status(503)]);
        let e = expert(&url, 2, 5_000);
        assert!(
            annotate_complex(&e, &request(Signal::None), 2, Default::default()).is_none(),
            "pending, not dropped"
        );
        assert_eq!(seen.lock().unwrap().len(), 2);
        assert_eq!(e.client.budget.left(), 0);
    }

    #[test]
    fn an_endpoint_that_stays_down_leaves_the_sample_pending() {
        let (url, seen) = server((0..8).map(|_| Reply::Status(502)).collect());
        let e = expert(&url, 100, 5_000);
        assert!(annotate_complex(&e, &request(Signal::None), 2, Default::default()).is_none());
        assert_eq!(seen.lock().unwrap().len(), 4, "one call: 1 attempt + 3 retries, then pending");
        assert_eq!(e.client.stats.failures.load(Ordering::SeqCst), 1);
    }

    #[test]
    fn unparseable_answers_are_reasked_then_dropped() {
        let (url, _) = server(vec![
            Reply::Content("action: lateral=straight; longitudinal=stop"),
            Reply::Content("nonsense"),
            Reply::Content("environment: weather=sunny"),
        ]);
        let e = expert(&url, 100, 5_000);
        let rec = annotate_complex(&e, &request(Signal::None), 1, Default::default()).unwrap();
        assert_eq!(rec.status, Status::Dropped);
        assert_eq!(rec.violations_seen, vec!["format".to_string(), "format".to_string()]);
        assert_eq!(rec.calls, 3);
    }

    #[test]
    fn a_client_error_is_not_retried() {
        let (url, seen) =
            server(vec![Reply::Status(400), Reply::Content("action: lateral=straight; longitudinal=stop")]);
        let e = expert(&url, 100, 5_000);
        assert!(matches!(
            e.choose_action(&request(Signal::None)),
            Err(ExpertError::Transport { attempts: 1, .. })
        ));
        assert_eq!(seen.lock().unwrap().len(), 1);
    }
}
