//! The public services of a serving instance without the pipeline: creates `frames` and
//! `decisions` of an instance, writes the connection file a client reads, and answers every
//! frame with a decision whose record echoes the header and a checksum of the pixels (read in
//! place). A client (Rust, Python, C) can be tried against it with no model loaded.
//!
//!     cargo run -p dualpath-tensorbus --example live_echo -- INSTANCE CONNECTION_JSON [FRAMES]
//!
//! It stops after FRAMES frames (default: never) or on Ctrl-C.

use std::time::Duration;

use dualpath_tensorbus::{
    live::connection_info, monotonic_ns, wait_any, Bus, BusOptions, CameraSubscriber, DecisionMessage,
    DecisionPublisher, InstanceId, StageId,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(instance), Some(conn)) = (args.first(), args.get(1)) else {
        return Err("usage: live_echo INSTANCE CONNECTION_JSON [FRAMES]".into());
    };
    let limit: Option<u64> = args.get(2).map(|n| n.parse()).transpose()?;
    let instance = InstanceId::new(instance)?;
    let options = BusOptions::default();
    let bus = Bus::open(&instance, StageId::Supervisor, options.clone())?;
    let frames = CameraSubscriber::new(bus.node(), &instance)?;
    let decisions = DecisionPublisher::new(bus.node(), &instance)?;
    std::fs::write(
        conn,
        serde_json::to_string_pretty(&connection_info(&instance, &options, 1920 * 1080 * 4)?)?,
    )?;
    println!("live_echo: ready on {} and {}", frames.service_name(), decisions.service_name());
    let mut seen = 0u64;
    while limit.is_none_or(|n| seen < n) {
        wait_any(&[frames.listener()], Duration::from_millis(100))?;
        while let Some(sample) = frames.next()? {
            let h = *sample.header();
            let record = match sample.pixels() {
                Ok(px) => {
                    let sum: u64 = px.iter().map(|&b| b as u64).sum();
                    format!(
                        "{{\"frame_id\": {}, \"width\": {}, \"height\": {}, \"pixel_sum\": {sum}}}",
                        h.frame_id, h.width, h.height
                    )
                }
                Err(reason) => serde_json::json!({ "frame_id": h.frame_id, "bad_input": reason }).to_string(),
            };
            let msg = DecisionMessage::new(h.source_id, h.frame_id, h.capture_ns, monotonic_ns(), &record)
                .ok_or("record too long")?;
            decisions.send(msg)?;
            seen += 1;
        }
    }
    Ok(())
}
