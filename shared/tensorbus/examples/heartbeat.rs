//! Heartbeats: a stage beats on its heartbeat topic, the supervisor's health monitor sees the
//! beats, then reports the missed deadline when the stage falls silent.
//!
//! `cargo run -p dualpath-tensorbus --example heartbeat`

use std::time::{Duration, Instant};

use dualpath_tensorbus::{
    purge_instance, Bus, BusOptions, HealthEvent, HealthMonitor, Heartbeater, InstanceId, StageId, StageState,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let instance = InstanceId::unique("example-hb");
    let options = BusOptions { heartbeat_deadline: Duration::from_millis(200), ..BusOptions::default() };
    {
        let supervisor = Bus::open(&instance, StageId::Supervisor, options.clone())?;
        let encoder = Bus::open(&instance, StageId::Encoder, options.clone())?;
        let mut monitor = HealthMonitor::new(&supervisor, &[StageId::Encoder])?;
        let heart = Heartbeater::new(&encoder)?;

        for frame in 0..3 {
            heart.beat(StageState::Busy, Some(frame))?;
            for ev in monitor.wait(Duration::from_millis(50))? {
                if let HealthEvent::Beat(hb) = ev {
                    println!(
                        "beat #{} of {:?}: {:?} on frame {}",
                        hb.sequence,
                        hb.stage(),
                        hb.state(),
                        hb.frame_id
                    );
                }
            }
        }
        // Silence: the monitor wakes at the deadline and reports it once.
        let start = Instant::now();
        'watch: while start.elapsed() < Duration::from_secs(1) {
            for ev in monitor.wait(Duration::from_millis(100))? {
                if let HealthEvent::MissedDeadline { stage, silent_for } = ev {
                    println!(
                        "{stage} missed its heartbeat deadline (silent for {} ms)",
                        silent_for.as_millis()
                    );
                    break 'watch;
                }
            }
        }
    }
    purge_instance(&instance, &options)?;
    Ok(())
}
