//! Publish a tensor message and read it in place: the encoder -> arbiter hop of the pipeline in
//! one process (two nodes of one instance).
//!
//! `cargo run -p dualpath-tensorbus --example publish_tensor`

use std::time::Duration;

use dualpath_tensorbus::{
    purge_instance, Bus, BusOptions, DType, InstanceId, StageId, TensorPublisher, TensorSpec,
    TensorSubscriber, Topic,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let instance = InstanceId::unique("example-tensor");
    let options = BusOptions::default();
    {
        let encoder = Bus::open(&instance, StageId::Encoder, options.clone())?;
        let arbiter = Bus::open(&instance, StageId::Arbiter, options.clone())?;
        let features = TensorSubscriber::new(&arbiter, Topic::Features)?;
        let publisher = TensorPublisher::new(&encoder, Topic::Features, 1 << 20)?;

        let specs = [TensorSpec::new("embeds", DType::F32, &[16, 64])];
        let mut sample = publisher.loan(0, &specs)?;
        // The producer writes straight into shared memory.
        for (i, v) in sample.tensor_mut::<f32>(0)?.iter_mut().enumerate() {
            *v = i as f32;
        }
        sample.send()?;

        let frame = features.receive_timeout(Duration::from_secs(1))?.ok_or("no sample within 1 s")?;
        let embeds: &[f32] = frame.as_slice(0)?;
        println!(
            "frame {}: tensor `{}` {:?}, {} values read in place, last {}, hop {} us",
            frame.frame_id(),
            frame.tensor(0)?.name(),
            frame.tensor(0)?.shape(),
            embeds.len(),
            embeds[embeds.len() - 1],
            frame.hop_ns() / 1000
        );
    }
    purge_instance(&instance, &options)?;
    Ok(())
}
