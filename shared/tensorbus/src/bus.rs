//! A pipeline instance on this machine: its id, the iceoryx2 configuration, the node of this
//! process, service naming, dead-node cleanup and the instance's files.

use std::path::{Path as StdPath, PathBuf};
use std::sync::Once;
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::prelude::*;

use crate::error::BusError;
use crate::topic::{StageId, Topic};

/// The shipped `configs/iceoryx2.toml`, embedded so every binary and test loads the same
/// configuration whatever its working directory.
pub const EMBEDDED_ICEORYX2_CONFIG: &str = include_str!("../../../configs/iceoryx2.toml");

/// Environment variable naming an iceoryx2 config file that replaces the embedded one.
pub const CONFIG_ENV: &str = "DUALPATH_IOX2_CONFIG";

/// Longest accepted instance id.
pub const MAX_INSTANCE_LEN: usize = 40;

/// Where POSIX shared memory lives on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// The id of one pipeline instance: every service name is `dualpath/<instance>/<topic>` and
/// every file `<prefix><instance>_...`, so two instances never collide.
///
/// ASCII letters, digits and `-`, 1..=[`MAX_INSTANCE_LEN`] bytes. `_` is excluded because it
/// ends the instance part of the file prefix: with it, instance `a` would see the files of
/// instance `a_b`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct InstanceId(String);

impl InstanceId {
    /// Validates an instance id.
    pub fn new(id: &str) -> Result<InstanceId, BusError> {
        let reason = if id.is_empty() {
            Some("empty")
        } else if id.len() > MAX_INSTANCE_LEN {
            Some("longer than 40 bytes")
        } else if !id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-') {
            Some("only ASCII letters, digits and '-' are allowed")
        } else {
            None
        };
        match reason {
            Some(reason) => Err(BusError::InvalidInstanceId { id: id.to_owned(), reason }),
            None => Ok(InstanceId(id.to_owned())),
        }
    }

    /// A fresh id, unique on this machine: `<tag>-<pid>-<ns>` (the tag is sanitised and
    /// truncated). For tests and ad-hoc runs.
    pub fn unique(tag: &str) -> InstanceId {
        let tag: String =
            tag.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).take(12).collect();
        let id = format!(
            "{}-{}-{:x}",
            if tag.is_empty() { "dp" } else { &tag },
            std::process::id(),
            crate::clock::monotonic_ns()
        );
        InstanceId(id.chars().take(MAX_INSTANCE_LEN).collect())
    }

    /// The id.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for InstanceId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Settings of [`Bus::open`].
#[derive(Debug, Clone)]
pub struct BusOptions {
    /// An iceoryx2 config file; `None` uses [`CONFIG_ENV`] if set, else the embedded copy of
    /// `configs/iceoryx2.toml`.
    pub iceoryx2_config: Option<PathBuf>,
    /// Maximum time between two heartbeats of a stage; the heartbeat event services carry it
    /// as their iceoryx2 deadline. Every process of an instance must use the same value
    /// (iceoryx2 refuses to open a service whose deadline differs).
    pub heartbeat_deadline: Duration,
    /// The iceoryx2 node name (shown by `iox2 node list`); default `dualpath-<stage>`.
    pub node_name: Option<String>,
    /// The run key: with one, every message sent is signed and every message received must
    /// verify (`auth`); without, messages carry no MAC and none is checked. Every process of
    /// an instance must agree.
    pub key: Option<crate::RunKey>,
    /// The supervisor run the key is bound to, where the key outlives runs (a key file):
    /// every topic but [`Topic::Session`] then signs under [`crate::RunKey::for_session`]
    /// (`crate::session`). `None`: the key is the run's own.
    pub session: Option<crate::RunSession>,
}

impl BusOptions {
    /// The default options with the iceoryx2 node name `name`.
    pub fn named(name: &str) -> BusOptions {
        BusOptions { node_name: Some(name.to_owned()), ..BusOptions::default() }
    }
}

impl Default for BusOptions {
    fn default() -> Self {
        BusOptions {
            iceoryx2_config: None,
            heartbeat_deadline: Duration::from_millis(1000),
            node_name: None,
            key: None,
            session: None,
        }
    }
}

/// Counts of one dead-node cleanup.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes whose resources were removed.
    pub cleaned: u64,
    /// Dead nodes that could not be cleaned (permissions, another cleaner).
    pub failed: u64,
}

/// One pipeline instance as seen from one process: owns the process's iceoryx2 node and the
/// instance's configuration; every port of the process is created through it.
#[derive(Debug)]
pub struct Bus {
    instance: InstanceId,
    stage: StageId,
    config: Config,
    options: BusOptions,
    // `Option` only so `Drop` can release the node before looking for leftovers.
    node: Option<Node<ipc::Service>>,
}

impl Drop for Bus {
    /// Drops the node; if it was the instance's last node on this machine, also removes the
    /// instance's iceoryx2 global management segment (a small persistent shared-memory file
    /// iceoryx2 keeps per file prefix for its node counter), so a finished instance leaves
    /// no file behind. Ports created from this bus should be dropped before it (declare
    /// them after the bus); a port still alive keeps the node alive, and then nothing is
    /// removed.
    fn drop(&mut self) {
        drop(self.node.take());
        remove_global_mgmt_if_last(&self.config);
    }
}

/// Removes the management segment of `config`'s prefix when no node of it is left (what a
/// process does after dropping its node, so the last one out leaves no file).
pub(crate) fn remove_global_mgmt_if_last(config: &Config) {
    match list_nodes(config) {
        Ok(nodes) if nodes.is_empty() => remove_global_mgmt(config),
        Ok(_) => {}
        Err(e) => tracing::debug!(error = %e, "not removing the management segment"),
    }
}

fn remove_global_mgmt(config: &Config) {
    let prefix = config.global.prefix.as_string().to_string();
    let mut files = Vec::new();
    if collect_prefixed(StdPath::new(SHM_DIR), &prefix, false, &mut files).is_err() {
        return;
    }
    for f in files.iter().filter(|f| f.to_string_lossy().ends_with(".global_mgmt")) {
        match std::fs::remove_file(f) {
            Ok(()) => tracing::debug!(file = %f.display(), "removed management segment"),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => tracing::warn!(file = %f.display(), error = %e, "could not remove management segment"),
        }
    }
}

impl Bus {
    /// Joins `instance` as `stage`: loads the iceoryx2 config, derives the instance's file
    /// prefix, installs the iceoryx2 -> tracing log bridge (once per process) and creates the
    /// node (which cleans up dead nodes of the instance, iceoryx2's default).
    pub fn open(instance: &InstanceId, stage: StageId, options: BusOptions) -> Result<Bus, BusError> {
        let config = instance_config(instance, &options)?;
        let node_name = options.node_name.clone().unwrap_or_else(|| stage_node_name(stage));
        let node = create_node(&node_name, &config)?;
        tracing::debug!(instance = %instance, stage = %stage, node = %node_name, "joined pipeline bus");
        Ok(Bus { instance: instance.clone(), stage, config, options, node: Some(node) })
    }

    /// The instance id.
    pub fn instance(&self) -> &InstanceId {
        &self.instance
    }

    /// The stage this process runs.
    pub fn stage(&self) -> StageId {
        self.stage
    }

    /// The options the bus was opened with.
    pub fn options(&self) -> &BusOptions {
        &self.options
    }

    /// The iceoryx2 node of this process.
    pub fn node(&self) -> &Node<ipc::Service> {
        self.node.as_ref().expect("the node lives until the bus is dropped")
    }

    /// The instance's iceoryx2 configuration (the loaded config with the instance prefix).
    pub fn iceoryx2_config(&self) -> &Config {
        &self.config
    }

    /// `dualpath/<instance>/<topic>`.
    pub fn service_name(&self, topic: Topic) -> String {
        service_name(&self.instance, topic)
    }

    /// The key messages of `topic` are signed with on this bus: the run key (of the session,
    /// when the bus has one; [`Topic::Session`] itself is signed under the key as given)
    /// derived for the topic's full service name (`None` on an unkeyed bus). Binding the MAC
    /// to the instance, the topic and the supervisor run refuses a message replayed onto
    /// another topic, instance or run.
    pub fn topic_key(&self, topic: Topic) -> Option<crate::RunKey> {
        let key = self.options.key.as_ref()?;
        let name = self.service_name(topic);
        Some(match &self.options.session {
            Some(s) if topic != Topic::Session => key.for_session(s).derive(&name),
            _ => key.derive(&name),
        })
    }

    pub(crate) fn iox_service_name(&self, topic: Topic) -> Result<ServiceName, BusError> {
        iox_service_name(&self.service_name(topic))
    }

    /// Removes the resources of every dead node of this instance (iceoryx2's
    /// `Node::try_cleanup_dead_nodes`). A dead subscriber stays counted by its service until
    /// this runs, so the supervisor calls it after every death it sees and before a restart.
    pub fn cleanup_dead_nodes(&self) -> CleanupReport {
        let state = self.node().try_cleanup_dead_nodes();
        let report = CleanupReport { cleaned: state.cleanups, failed: state.failed_cleanups };
        if report.cleaned > 0 || report.failed > 0 {
            tracing::info!(instance = %self.instance, cleaned = report.cleaned, failed = report.failed, "dead-node cleanup");
        }
        report
    }

    /// Node ids and pids of the instance's nodes, alive and dead.
    pub fn list_nodes(&self) -> Result<Vec<NodeInfo>, BusError> {
        list_nodes(&self.config)
    }
}

/// A node of an instance, as listed by [`Bus::list_nodes`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    /// iceoryx2 node name, if its details were readable.
    pub name: Option<String>,
    /// Process id, if its details were readable.
    pub pid: Option<i32>,
    /// Whether the owning process is alive.
    pub alive: bool,
}

/// The iceoryx2 node name a stage's process joins as, unless its options name another:
/// `dualpath-<stage>` (the supervisor's is how clients find a live server).
pub fn stage_node_name(stage: StageId) -> String {
    format!("dualpath-{}", stage.name())
}

pub(crate) fn list_nodes(config: &Config) -> Result<Vec<NodeInfo>, BusError> {
    use iceoryx2::node::NodeView;
    let mut out = Vec::new();
    Node::<ipc::Service>::list(config, |state| {
        let (details, alive) = match &state {
            NodeState::Alive(v) => (v.details().clone(), true),
            NodeState::Dead(v) => (v.details().clone(), false),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => (None, true),
        };
        out.push(NodeInfo {
            name: details.as_ref().map(|d| d.name().as_str().to_owned()),
            pid: details.as_ref().map(|d| d.process_id().value()),
            alive,
        });
        CallbackProgression::Continue
    })
    .map_err(|e| BusError::Cleanup { what: format!("listing nodes failed: {e:?}") })?;
    Ok(out)
}

/// A service name as iceoryx2 takes it.
pub(crate) fn iox_service_name(name: &str) -> Result<ServiceName, BusError> {
    ServiceName::new(name)
        .map_err(|e| BusError::InvalidName { name: name.to_string(), reason: format!("{e:?}") })
}

/// Creates this process's node on an instance's config, as every process of an instance
/// does (a stage, the supervisor, a client): the iceoryx2 -> tracing log bridge installed
/// (once per process), the root folder created owner-only or refused when unsafe (iceoryx2
/// would create a missing one open to the group, which every later process then refuses),
/// no iceoryx2 signal handling (each binary handles SIGTERM itself), and the instance's
/// management segment taken back to owner-only.
pub(crate) fn create_node(node_name: &str, config: &Config) -> Result<Node<ipc::Service>, BusError> {
    install_log_bridge();
    ensure_private_root(StdPath::new(&config.global.root_path().as_string().to_string()))?;
    let name = NodeName::new(node_name)
        .map_err(|e| BusError::InvalidName { name: node_name.to_string(), reason: format!("{e:?}") })?;
    let node = NodeBuilder::new()
        .name(&name)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| BusError::Node { name: node_name.to_string(), source: BusError::boxed(e) })?;
    // iceoryx2 creates the instance's management segment readable and writable by every
    // user; take it back to owner-only before any other process can learn its name.
    restrict_instance_shm(config)?;
    Ok(node)
}

/// Points `config` at the root folder `root` (`origin` names where it came from, in errors).
fn set_root(config: &mut Config, root: &str, origin: &str) -> Result<(), BusError> {
    let path = Path::new(root.as_bytes()).map_err(|e| BusError::Config {
        origin: origin.to_string(),
        reason: format!("root folder {root:?}: {e:?}"),
    })?;
    config.global.set_root_path(&path);
    Ok(())
}

/// Sets `config`'s file prefix.
fn set_prefix(config: &mut Config, prefix: &str) -> Result<(), BusError> {
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| BusError::InvalidName { name: prefix.to_string(), reason: format!("{e:?}") })?;
    Ok(())
}

/// The base config pointed at another process's root folder and file prefix, as a serving
/// instance's connection file gives them (`live::connection_info`).
pub fn config_at(options: &BusOptions, root: &str, prefix: &str) -> Result<Config, BusError> {
    let mut config = base_config(options)?;
    set_root(&mut config, root, "the connection file")?;
    set_prefix(&mut config, prefix)?;
    Ok(config)
}

/// `dualpath/<instance>/<topic>`.
pub fn service_name(instance: &InstanceId, topic: Topic) -> String {
    format!("dualpath/{}/{}", instance, topic.path())
}

/// Loads the base iceoryx2 config (file or embedded) without any instance prefix. The
/// embedded config's root folder is this user's [`private_root`]; a config file keeps its own
/// `root-path`, which [`Bus::open`] holds to the same rules.
pub fn base_config(options: &BusOptions) -> Result<Config, BusError> {
    let path = options.iceoryx2_config.clone().or_else(|| std::env::var_os(CONFIG_ENV).map(PathBuf::from));
    let embedded = path.is_none();
    let (origin, text) = match path {
        Some(p) => {
            let text = std::fs::read_to_string(&p)
                .map_err(|e| BusError::Config { origin: p.display().to_string(), reason: e.to_string() })?;
            (p.display().to_string(), text)
        }
        None => ("embedded configs/iceoryx2.toml".to_owned(), EMBEDDED_ICEORYX2_CONFIG.to_owned()),
    };
    let mut config = toml::from_str::<Config>(&text)
        .map_err(|e| BusError::Config { origin: origin.clone(), reason: e.to_string() })?;
    if embedded {
        set_root(&mut config, &format!("{}/", private_root().display()), &origin)?;
    }
    Ok(config)
}

/// This user's iceoryx2 root folder: `$XDG_RUNTIME_DIR/dualpath-iox2` (a per-user, 0700
/// tmpfs under systemd-logind), else `/tmp/dualpath-iox2-<uid>`. Every process of a run
/// inherits the environment, so all of them agree on it.
pub fn private_root() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").filter(|d| !d.is_empty()) {
        Some(dir) => PathBuf::from(dir).join("dualpath-iox2"),
        None => PathBuf::from(format!("/tmp/dualpath-iox2-{}", euid())),
    }
}

/// Creates `root` owner-only (0700) when it is absent, and refuses to use it when it is a
/// symlink or not a directory, is owned by another user, or is open to group or others: a
/// folder someone else created in a shared `/tmp` (squatting) is never trusted.
pub fn ensure_private_root(root: &StdPath) -> Result<(), BusError> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt};
    let unsafe_root = |reason: String| BusError::UnsafeRoot { path: root.to_path_buf(), reason };
    match std::fs::DirBuilder::new().mode(0o700).create(root) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(BusError::Io { what: format!("creating {}", root.display()), source: e }),
    }
    let meta = std::fs::symlink_metadata(root)
        .map_err(|e| BusError::Io { what: format!("reading {}", root.display()), source: e })?;
    if meta.file_type().is_symlink() || !meta.is_dir() {
        return Err(unsafe_root("is a symlink or not a directory".into()));
    }
    let me = euid();
    if meta.uid() != me {
        return Err(unsafe_root(format!("is owned by uid {}, not by this user (uid {me})", meta.uid())));
    }
    if meta.mode() & 0o077 != 0 {
        return Err(unsafe_root(format!(
            "has mode {:o}; it must be owner-only (0700)",
            meta.mode() & 0o7777
        )));
    }
    Ok(())
}

/// This process's effective uid.
fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// Sets every shared-memory file of the config's prefix that this user owns and that group
/// or others may access to owner-only (0600).
fn restrict_instance_shm(config: &Config) -> Result<(), BusError> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let prefix = config.global.prefix.as_string().to_string();
    let mut files = Vec::new();
    collect_prefixed(StdPath::new(SHM_DIR), &prefix, false, &mut files)?;
    let me = euid();
    for f in files {
        let Ok(meta) = std::fs::symlink_metadata(&f) else { continue };
        if meta.uid() != me || meta.mode() & 0o077 == 0 || !meta.is_file() {
            continue;
        }
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600))
            .map_err(|e| BusError::Io { what: format!("making {} owner-only", f.display()), source: e })?;
        tracing::debug!(file = %f.display(), "made owner-only");
    }
    Ok(())
}

/// The instance's config: the base config with the prefix `<base prefix><instance>_`.
pub fn instance_config(instance: &InstanceId, options: &BusOptions) -> Result<Config, BusError> {
    let mut config = base_config(options)?;
    let prefix = format!("{}{}_", config.global.prefix.as_string(), instance);
    set_prefix(&mut config, &prefix)?;
    Ok(config)
}

/// The file-name prefix of every file of `instance`.
pub fn instance_prefix(instance: &InstanceId, options: &BusOptions) -> Result<String, BusError> {
    Ok(instance_config(instance, options)?.global.prefix.as_string().to_string())
}

/// Every file of `instance` on this machine: shared-memory segments in `/dev/shm` and the
/// files under iceoryx2's root path (static service configs, node monitors, event sockets)
/// whose name starts with the instance prefix. Empty once every process of the instance has
/// dropped its ports and nodes.
pub fn instance_files(instance: &InstanceId, options: &BusOptions) -> Result<Vec<PathBuf>, BusError> {
    let config = instance_config(instance, options)?;
    let prefix = config.global.prefix.as_string().to_string();
    let mut out = Vec::new();
    collect_prefixed(StdPath::new(SHM_DIR), &prefix, false, &mut out)?;
    let root = config.global.root_path().as_string().to_string();
    collect_prefixed(StdPath::new(&root), &prefix, true, &mut out)?;
    out.sort();
    Ok(out)
}

fn collect_prefixed(
    dir: &StdPath,
    prefix: &str,
    recurse: bool,
    out: &mut Vec<PathBuf>,
) -> Result<(), BusError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(BusError::Io { what: format!("listing {}", dir.display()), source: e }),
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false);
        if is_dir {
            if recurse {
                collect_prefixed(&path, prefix, true, out)?;
            }
        } else if entry.file_name().to_string_lossy().starts_with(prefix) {
            out.push(path);
        }
    }
    Ok(())
}

/// Cleans the dead nodes of `instance` from outside (a short-lived node of its own; creating
/// it runs iceoryx2's cleanup, then an explicit pass). For a supervisor that starts after a
/// crash of the previous one: stages then reattach with `open_or_create`.
pub fn cleanup_dead_nodes(instance: &InstanceId, options: &BusOptions) -> Result<CleanupReport, BusError> {
    let bus = Bus::open(
        instance,
        StageId::Supervisor,
        BusOptions { node_name: Some("dualpath-cleaner".into()), ..options.clone() },
    )?;
    Ok(bus.cleanup_dead_nodes())
}

/// Last resort after a crash of a whole instance: cleans dead nodes, then deletes every
/// remaining file of the instance ([`instance_files`]). Refuses (and deletes nothing) while
/// any node of the instance is alive. Returns the number of files removed.
pub fn purge_instance(instance: &InstanceId, options: &BusOptions) -> Result<usize, BusError> {
    cleanup_dead_nodes(instance, options)?;
    let config = instance_config(instance, options)?;
    let alive: Vec<_> = list_nodes(&config)?.into_iter().filter(|n| n.alive).collect();
    if !alive.is_empty() {
        return Err(BusError::Cleanup {
            what: format!("instance {instance} still has live nodes: {alive:?}"),
        });
    }
    let files = instance_files(instance, options)?;
    for f in &files {
        if let Err(e) = std::fs::remove_file(f) {
            if e.kind() != std::io::ErrorKind::NotFound {
                return Err(BusError::Io { what: format!("removing {}", f.display()), source: e });
            }
        }
    }
    if !files.is_empty() {
        tracing::warn!(instance = %instance, removed = files.len(), "purged stale instance files");
    }
    Ok(files.len())
}

/// Forwards iceoryx2's log messages to `tracing` (target `iceoryx2`). iceoryx2's own level
/// filter is set from `IOX2_LOG_LEVEL`, default `warn`.
fn install_log_bridge() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        static BRIDGE: TracingLog = TracingLog;
        if !iceoryx2_log::set_logger(&BRIDGE) {
            tracing::debug!("iceoryx2 logger already installed; not bridging to tracing");
        }
        set_log_level_from_env_or(LogLevel::Warn);
    });
}

struct TracingLog;

impl iceoryx2_log::Log for TracingLog {
    fn log(
        &self,
        log_level: LogLevel,
        origin: core::fmt::Arguments,
        formatted_message: core::fmt::Arguments,
    ) {
        match log_level {
            LogLevel::Trace => tracing::trace!(target: "iceoryx2", origin = %origin, "{formatted_message}"),
            LogLevel::Debug => tracing::debug!(target: "iceoryx2", origin = %origin, "{formatted_message}"),
            LogLevel::Info => tracing::info!(target: "iceoryx2", origin = %origin, "{formatted_message}"),
            LogLevel::Warn => tracing::warn!(target: "iceoryx2", origin = %origin, "{formatted_message}"),
            LogLevel::Error | LogLevel::Fatal => {
                tracing::error!(target: "iceoryx2", origin = %origin, "{formatted_message}")
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_config_parses_and_sets_root_and_prefix() {
        let c = base_config(&BusOptions::default()).unwrap();
        assert_eq!(c.global.prefix.as_string().to_string(), "dp_");
        assert_eq!(c.global.root_path().as_string().to_string(), format!("{}/", private_root().display()));
        assert_eq!(c.defaults.publish_subscribe.publisher_allocation_strategy, AllocationStrategy::Static);
    }

    #[test]
    fn a_message_signed_for_one_topic_or_instance_is_refused_on_another() {
        use crate::{FixedMessage, ReportStatus, StageReport};
        let key = crate::RunKey::generate().unwrap();
        let open = |tag: &str| {
            let id = InstanceId::unique(tag);
            Bus::open(
                &id,
                StageId::Supervisor,
                BusOptions { key: Some(key.clone()), ..BusOptions::default() },
            )
            .unwrap()
        };
        let (a, b) = (open("topic-key-a"), open("topic-key-b"));
        let encoder = Topic::Report(StageId::Encoder);
        let arbiter = Topic::Report(StageId::Arbiter);
        let mut report = StageReport::new(3, StageId::Encoder, ReportStatus::Ok, 1, 2);
        report.sign(&a.topic_key(encoder).unwrap());
        assert!(report.verify(&a.topic_key(encoder).unwrap()).is_ok());
        // The same shared key, another topic or another instance: refused.
        assert!(report.verify(&a.topic_key(arbiter).unwrap()).is_err());
        assert!(report.verify(&b.topic_key(encoder).unwrap()).is_err());
        assert!(report.verify(&key).is_err(), "the raw key signs nothing");
    }

    #[test]
    fn a_message_signed_in_one_supervisor_run_is_refused_in_the_next() {
        use crate::{FixedMessage, ReportStatus, RunSession, SessionAnnouncement, StageReport};
        // One instance, one key file's key, two supervisor runs (as a restart makes them).
        let key = crate::RunKey::generate().unwrap();
        let id = InstanceId::unique("session-key");
        let open = |session: Option<RunSession>| {
            let options = BusOptions { key: Some(key.clone()), session, ..BusOptions::default() };
            Bus::open(&id, StageId::Supervisor, options).unwrap()
        };
        let (first, second) = (RunSession::begin().unwrap(), RunSession::begin().unwrap());
        let (run1, run2, run2_again) = (open(Some(first)), open(Some(second)), open(Some(second)));
        let encoder = Topic::Report(StageId::Encoder);
        let mut report = StageReport::new(3, StageId::Encoder, ReportStatus::Ok, 1, 2);
        report.sign(&run1.topic_key(encoder).unwrap());
        assert!(report.verify(&run1.topic_key(encoder).unwrap()).is_ok());
        // Recorded in run 1 (frame 3 of run 2 has the same id): refused in run 2.
        assert!(report.verify(&run2.topic_key(encoder).unwrap()).is_err());
        report.sign(&run2.topic_key(encoder).unwrap());
        assert!(report.verify(&run2_again.topic_key(encoder).unwrap()).is_ok(), "one run, one key");
        // The announcement itself is signed under the key alone: a stage that knows no run
        // yet can check it.
        let mut a = SessionAnnouncement::of(&second);
        a.sign(&run2.topic_key(Topic::Session).unwrap());
        assert!(a.verify(&open(None).topic_key(Topic::Session).unwrap()).is_ok());
        assert!(a.verify(&run1.topic_key(Topic::Session).unwrap()).is_ok());
        assert_eq!(a.session(), second);
    }

    #[test]
    fn a_refused_root_folder_says_how_to_get_a_private_one() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("dualpath-squat-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir(&dir).unwrap();
        // As a squatter leaves it: open to everyone (here, ours; another user's reads the same).
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = ensure_private_root(&dir).unwrap_err().to_string();
        assert!(
            e.contains("set XDG_RUNTIME_DIR to an owner-only folder") && e.contains("RuntimeDirectory="),
            "{e}"
        );
        std::fs::remove_dir(&dir).unwrap();
    }

    #[test]
    fn a_root_folder_of_another_user_or_open_to_others_is_refused() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("dualpath-root-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        ensure_private_root(&dir).unwrap();
        let mode = std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = ensure_private_root(&dir).unwrap_err();
        assert!(e.to_string().contains("owner-only"), "{e}");
        std::fs::remove_dir(&dir).unwrap();
        std::os::unix::fs::symlink("/", &dir).unwrap();
        assert!(ensure_private_root(&dir).unwrap_err().to_string().contains("symlink"));
        std::fs::remove_file(&dir).unwrap();
        if euid() == 0 {
            std::fs::create_dir(&dir).unwrap();
            std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700)).unwrap();
            std::os::unix::fs::chown(&dir, Some(65534), None).unwrap();
            let e = ensure_private_root(&dir).unwrap_err();
            assert!(e.to_string().contains("owned by uid 65534"), "{e}");
            std::fs::remove_dir(&dir).unwrap();
        }
    }

    #[test]
    fn instance_ids_are_validated() {
        assert!(InstanceId::new("run-01").is_ok());
        assert!(InstanceId::new("").is_err());
        assert!(InstanceId::new("a_b").is_err());
        assert!(InstanceId::new("a/b").is_err());
        assert!(InstanceId::new(&"x".repeat(41)).is_err());
        let u = InstanceId::unique("some test/name");
        assert!(InstanceId::new(u.as_str()).is_ok(), "{u}");
    }

    #[test]
    fn names_carry_the_instance() {
        let i = InstanceId::new("abc").unwrap();
        assert_eq!(service_name(&i, Topic::Features), "dualpath/abc/features");
        assert_eq!(service_name(&i, Topic::Heartbeat(StageId::Encoder)), "dualpath/abc/heartbeat/encoder");
        assert_eq!(instance_prefix(&i, &BusOptions::default()).unwrap(), "dp_abc_");
    }
}
