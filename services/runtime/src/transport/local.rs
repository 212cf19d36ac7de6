//! The in-process floor: every stage in one thread, samples handed over through in-memory queues
//! (no copy to shared memory, no system call, no wake-up). It tells a user what process
//! isolation costs; it has no isolation at all (one stage's crash is everyone's).

use super::{Inlet, Outlet, Topic, Transport, TransportError};
use microhand_types::sample::Message;
use std::any::Any;
use std::cell::RefCell;
use std::collections::{HashMap, VecDeque};
use std::rc::Rc;

struct Chan<M> {
    subs: Vec<VecDeque<M>>,
    cap: usize,
    dropped: u64,
}

/// The in-memory topics of one thread. Clones share the topics (one clone per stage).
#[derive(Clone, Default)]
pub struct Local {
    topics: Rc<RefCell<HashMap<String, Rc<dyn Any>>>>,
}

impl Local {
    /// An empty set of topics.
    pub fn new() -> Self {
        Self::default()
    }

    fn chan<M: Message>(&self, topic: &Topic) -> Result<Rc<RefCell<Chan<M>>>, TransportError> {
        let mut t = self.topics.borrow_mut();
        let any = t
            .entry(topic.name.clone())
            .or_insert_with(|| {
                Rc::new(RefCell::new(Chan::<M> {
                    subs: Vec::new(),
                    cap: topic.spec.buffer.max(1),
                    dropped: 0,
                })) as Rc<dyn Any>
            })
            .clone();
        any.downcast::<RefCell<Chan<M>>>()
            .map_err(|_| TransportError::TypeMismatch {
                topic: topic.name.clone(),
            })
    }
}

/// A subscriber's queue.
pub struct LocalInlet<M: Message> {
    chan: Rc<RefCell<Chan<M>>>,
    idx: usize,
}

/// A publisher.
pub struct LocalOutlet<M: Message> {
    chan: Rc<RefCell<Chan<M>>>,
}

impl<M: Message> LocalOutlet<M> {
    /// Samples dropped because a subscriber's queue was full (the oldest is dropped).
    pub fn dropped(&self) -> u64 {
        self.chan.borrow().dropped
    }
}

impl<M: Message> Inlet<M> for LocalInlet<M> {
    fn receive(&mut self) -> Option<M> {
        self.chan.borrow_mut().subs.get_mut(self.idx)?.pop_front()
    }

    fn has_samples(&self) -> bool {
        self.chan
            .borrow()
            .subs
            .get(self.idx)
            .is_some_and(|q| !q.is_empty())
    }

    fn wait(&mut self, _timeout_ns: u64) -> bool {
        // One thread: nothing can arrive while it waits. The executor sleeps instead.
        self.has_samples()
    }

    fn clear_events(&mut self) -> bool {
        false
    }
}

impl<M: Message> Outlet<M> for LocalOutlet<M> {
    fn publish(&mut self, m: &M) -> bool {
        let mut c = self.chan.borrow_mut();
        let cap = c.cap;
        let mut dropped = 0;
        for q in &mut c.subs {
            // Capacity was reserved at open: no allocation here.
            if q.len() >= cap {
                q.pop_front();
                dropped += 1;
            }
            q.push_back(*m);
        }
        c.dropped += dropped;
        true
    }

    fn notify(&mut self) {}
}

impl Transport for Local {
    type Inlet<M: Message> = LocalInlet<M>;
    type Outlet<M: Message> = LocalOutlet<M>;

    fn name(&self) -> &'static str {
        "local"
    }

    fn inlet<M: Message>(
        &mut self,
        topic: &Topic,
        _wake: bool,
    ) -> Result<Self::Inlet<M>, TransportError> {
        let chan = self.chan::<M>(topic)?;
        let idx = {
            let mut c = chan.borrow_mut();
            let cap = c.cap;
            c.subs.push(VecDeque::with_capacity(cap));
            c.subs.len() - 1
        };
        Ok(LocalInlet { chan, idx })
    }

    fn outlet<M: Message>(&mut self, topic: &Topic) -> Result<Self::Outlet<M>, TransportError> {
        Ok(LocalOutlet {
            chan: self.chan::<M>(topic)?,
        })
    }

    fn pollable(&self) -> bool {
        true
    }

    fn blocking(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::sample::{MasterSample, SafetySample};

    #[test]
    fn fan_out_with_the_oldest_dropped_when_full() {
        let mut t = Local::new();
        let topic = Topic::of::<SafetySample>();
        let mut a = t.inlet::<SafetySample>(&topic, true).unwrap();
        let mut b = t.clone().inlet::<SafetySample>(&topic, false).unwrap();
        let mut out = t.outlet::<SafetySample>(&topic).unwrap();
        let cap = topic.spec.buffer as u64;
        for seq in 1..=cap + 2 {
            out.publish(&SafetySample {
                seq,
                ..SafetySample::default()
            });
        }
        assert_eq!(a.receive().map(|s| s.seq), Some(3));
        assert_eq!(b.latest().0.map(|s| s.seq), Some(cap + 2));
        assert_eq!(out.dropped(), 4);
        assert!(t.outlet::<MasterSample>(&topic).is_err(), "type mismatch");
    }
}
