//! Subscribe to a topic of fixed messages: wait on its event (the thread sleeps in the
//! kernel, no polling), take each message validated, and see a malformed one rejected with
//! its reason.
//!
//! `cargo run -p dualpath-tensorbus --example subscribe`

use std::time::Duration;

use dualpath_tensorbus::{
    monotonic_ns, purge_instance, Bus, BusOptions, InstanceId, MessagePublisher, MessageSubscriber, PComplex,
    RecvError, StageId, Topic,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let instance = InstanceId::unique("example-sub");
    let options = BusOptions::default();
    {
        let arbiter = Bus::open(&instance, StageId::Arbiter, options.clone())?;
        let supervisor = Bus::open(&instance, StageId::Supervisor, options.clone())?;
        let scores = MessageSubscriber::<PComplex>::new(&supervisor, Topic::PComplex)?;
        let publisher = MessagePublisher::<PComplex>::new(&arbiter, Topic::PComplex)?;

        let now = monotonic_ns();
        publisher.send(PComplex::new(0, 0.25, now, now))?;
        publisher.send(PComplex::new(1, 1.5, now, now))?; // out of [0, 1]: rejected
        publisher.send(PComplex::new(2, 0.75, now, now))?;

        loop {
            match scores.receive_timeout(Duration::from_millis(200)) {
                Ok(Some(m)) => println!("frame {}: P_complex {}", m.frame_id, m.p_complex),
                Ok(None) => break,
                Err(RecvError::Rejected(reason)) => println!("rejected: {reason}"),
                Err(RecvError::Bus(e)) => return Err(e.into()),
            }
        }
        println!("{} message(s) rejected", scores.rejected());
    }
    purge_instance(&instance, &options)?;
    Ok(())
}
