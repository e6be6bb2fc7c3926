//! The `main` of the stage binaries (`services/<stage>/main.rs`): the command line of a
//! stage process, then [`run_stage`] (or, for the shared decoder process,
//! [`run_shared_decoder`]).

use std::path::PathBuf;
use std::process::ExitCode;

use dualpath_tensorbus::StageId;

use crate::fault::FaultSpec;
use crate::process::{run_shared_decoder, run_stage, RunHandle, StageArgs};

/// Parses the arguments after the program name.
fn parse_args(args: impl IntoIterator<Item = String>) -> Result<StageArgs, String> {
    let mut config = None;
    let mut instance = None;
    let mut faults = Vec::new();
    let mut key_fd = None;
    let mut key_file = None;
    let mut live = false;
    let mut it = args.into_iter();
    while let Some(a) = it.next() {
        let mut value = |name: &str| it.next().ok_or_else(|| format!("{name} needs a value"));
        match a.as_str() {
            "--config" => config = Some(PathBuf::from(value("--config")?)),
            "--instance" => instance = Some(value("--instance")?),
            "--fault" => faults.push(value("--fault")?.parse::<FaultSpec>()?),
            "--live" => live = true,
            "--key-file" => key_file = Some(PathBuf::from(value("--key-file")?)),
            "--key-fd" => {
                let v = value("--key-fd")?;
                key_fd = Some(
                    v.parse::<i32>().map_err(|_| format!("--key-fd needs a descriptor number, not `{v}`"))?,
                );
            }
            other => return Err(format!("unexpected argument `{other}`")),
        }
    }
    Ok(StageArgs {
        config: config.ok_or("--config FILE is required")?,
        run: RunHandle { instance: instance.ok_or("--instance ID is required")?, key_fd, key_file },
        faults,
        live,
    })
}

fn usage_of(name: &str) -> String {
    format!(
        "usage: dualpath-{} --config FILE --instance ID (--key-fd FD | --key-file FILE) [--live] [--fault STAGE:KIND@FRAME[:MS]]...\n\
         A stage process of the dualpath pipeline, normally started by the supervisor (`dualpath run`,\n\
         `dualpath serve`), or by a service manager with --key-file (deploy/units/).\n\
         --live: the instance serves camera frames (`dualpath serve`).",
        name
    )
}

/// Logs of a dualpath process go to stderr, filtered by `RUST_LOG` (else `default_filter`),
/// coloured on a terminal. The one logging setup of every dualpath binary (the CLI's too).
pub fn init_logging(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr)
        .try_init();
}

/// The `main` of a stage binary: logs to stderr (`RUST_LOG`, default `info`), parses the
/// arguments, runs [`run_stage`]; exit 0 on a requested stop, 1 on an error before or while
/// serving (printed), 2 on bad arguments.
pub fn main(stage: StageId) -> ExitCode {
    main_of(stage.name(), |args| run_stage(stage, args))
}

/// The `main` of `dualpath-decoder`, the shared decoder process (`[decoder] layout =
/// "shared"`): as [`main`], running [`run_shared_decoder`].
pub fn main_shared_decoder() -> ExitCode {
    main_of(crate::supervisor::SHARED_DECODER, run_shared_decoder)
}

fn main_of(name: &str, run: impl FnOnce(&StageArgs) -> Result<(), crate::PipelineError>) -> ExitCode {
    init_logging("info");
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "--help" || a == "-h") {
        println!("{}", usage_of(name));
        return ExitCode::SUCCESS;
    }
    let args = match parse_args(args) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("dualpath-{name}: {e}\n{}", usage_of(name));
            return ExitCode::from(2);
        }
    };
    match run(&args) {
        Ok(()) => {
            tracing::info!("stopped");
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!(error = %e, "stage failed");
            eprintln!("dualpath-{name}: error: {e}");
            ExitCode::from(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(v: &[&str]) -> Result<StageArgs, String> {
        parse_args(v.iter().map(|s| s.to_string()))
    }

    #[test]
    fn stage_arguments_parse_and_name_what_is_wrong() {
        let a = args(&["--config", "c.toml", "--instance", "run-1", "--fault", "encoder:crash@3"]).unwrap();
        assert_eq!(a.config, PathBuf::from("c.toml"));
        assert_eq!(a.run.instance, "run-1");
        assert_eq!(a.faults.len(), 1);
        assert!(!a.live);
        assert!(args(&["--config", "c", "--instance", "x", "--live"]).unwrap().live);
        assert!(args(&["--instance", "x"]).unwrap_err().contains("--config"));
        assert!(args(&["--config", "c"]).unwrap_err().contains("--instance"));
        assert!(args(&["--config"]).unwrap_err().contains("needs a value"));
        assert!(args(&["--config", "c", "--instance", "x", "--bogus"]).unwrap_err().contains("--bogus"));
        assert!(args(&["--config", "c", "--instance", "x", "--fault", "encoder:melt@1"])
            .unwrap_err()
            .contains("unknown fault kind"));
    }
}
