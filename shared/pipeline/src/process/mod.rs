//! The stage processes: what `dualpath-preprocess`, `dualpath-encoder`, `dualpath-arbiter`,
//! `dualpath-fast-decoder` and `dualpath-slow-decoder` run ([`run_stage`]), and
//! `dualpath-decoder`, both decoder roles in one process ([`run_shared_decoder`]).
//!
//! Every stage: loads its part of the config and its model, joins the instance's bus (a
//! stage that shares a key file first waits for a supervisor run to join, and joins each
//! newer one with the same model: `session`), beats `Starting` then `Ready`, and serves frames until told to stop (SIGTERM, a `Shutdown`
//! control message, or its parent's death): it finishes the frame in hand, drops its ports and
//! node, and exits 0. It waits on its inputs' iceoryx2 events (never a sleep loop), beats at
//! least every `supervisor.heartbeat_interval_ms` (between decode tokens too), and sends one
//! [`StageReport`](dualpath_tensorbus::StageReport) per frame, after its output is written
//! and before it is sent. Tensors are read in place from the shared memory sample and
//! written into a loaned sample; the copies candle needs (into and out of its own storage)
//! are counted and reported.
//!
//! One generic runtime (the stage loop of `runtime`) does this for every stage: heartbeats,
//! control messages, cancellation, reports and faults are handled once. What differs per stage is its
//! [`Stage`](crate::stage::Stage) (the work, shared with the monolithic runner) and its
//! ports: how the inputs of its row of the topology table are read (and joined, for the
//! decoders) into the stage's input, and how its output is published.
//!
//! | module | holds |
//! |---|---|
//! | `command_line` | the binaries' `main`: arguments, logging, exit codes |
//! | `bootstrap` | the arguments' types, the run key, dying with the supervisor, compute settings |
//! | `runtime` | [`run_stage`], the per-process runtime and the one stage loop |
//! | `inbox` | the subscribers a stage reads frames from |
//! | `codec` | reading a stage's input in place, writing its output into a loaned sample |
//! | `ports` | how each stage's inputs are joined and its output published |
//! | `session` | the supervisor run a stage that shares a key file serves |
//! | `shared_decoder` | [`run_shared_decoder`]: both decoder roles in one process |

mod bootstrap;
mod codec;
mod command_line;
mod inbox;
mod ports;
mod runtime;
mod session;
mod shared_decoder;

pub use bootstrap::{RunHandle, StageArgs, SUPERVISOR_PID_ENV};
pub use command_line::{init_logging, main, main_shared_decoder};
pub use runtime::run_stage;
pub use shared_decoder::run_shared_decoder;
