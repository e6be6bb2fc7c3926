//! The subscribers a stage reads frames from, behind one trait ([`Inbox`]).

use dualpath_tensorbus::{
    monotonic_ns, Bus, ControlMessage, FrameTask, Listener, MessageSubscriber, TensorSample,
    TensorSubscriber, Topic,
};

use crate::PipelineError;

/// A subscriber a stage reads frames from.
pub(crate) trait Inbox: Sized {
    /// What one message on it is.
    type Item;
    /// Opens the subscriber of `topic`.
    fn open(bus: &Bus, topic: Topic) -> Result<Self, PipelineError>;
    /// Its event listener.
    fn events(&self) -> &Listener;
    /// The next valid item (pending events drained first).
    fn take(&self) -> Option<Self::Item>;
    /// The item's frame id and publish-to-receive time.
    fn stamp(item: &Self::Item) -> (u64, u64);
}

/// Implements [`Inbox`] for a subscriber type of the bus: `stamp` reads the item's frame id
/// and hop.
macro_rules! inbox {
    ($port:ty, $item:ty, |$i:ident| $stamp:expr) => {
        impl Inbox for $port {
            type Item = $item;
            fn open(bus: &Bus, topic: Topic) -> Result<Self, PipelineError> {
                Ok(<$port>::new(bus, topic)?)
            }
            fn events(&self) -> &Listener {
                self.listener()
            }
            fn take(&self) -> Option<$item> {
                let _ = self.drain_events();
                self.next_valid()
            }
            fn stamp($i: &$item) -> (u64, u64) {
                $stamp
            }
        }
    };
}

inbox!(MessageSubscriber<FrameTask>, FrameTask, |t| (t.frame_id, monotonic_ns().saturating_sub(t.issued_ns)));
inbox!(MessageSubscriber<ControlMessage>, ControlMessage, |m| (m.frame_id, 0));
inbox!(TensorSubscriber, TensorSample, |s| (s.frame_id(), s.hop_ns()));
