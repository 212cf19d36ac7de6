//! The one process runtime of MicroHand.
//!
//! Each service library implements [`Stage`]: its computation, with no IO, no clock read and no
//! allocation. Everything else a process does is written once, here: the ports ([`Transport`]:
//! iceoryx2, Unix datagram sockets, or every stage in one thread), the wait strategies
//! ([`Waiter`]), sequence and gap checks, publish stamps, latency histograms ([`latency`]),
//! the status report, signals and the real-time setup ([`process`]), the run's event log
//! ([`events`]). Every process is `microhand service <role>` of the one binary ([`Role`]).
//!
//! ```
//! use microhand_runtime::{Role, transport::{Topic, Transport, Inlet, Outlet, local::Local}};
//! use microhand_types::sample::SafetySample;
//! // Two ports of the in-process transport: what one stage publishes, the next one takes.
//! let mut t = Local::new();
//! let topic = Topic::of::<SafetySample>();
//! let mut inlet = t.inlet::<SafetySample>(&topic, true)?;
//! let mut outlet = t.outlet::<SafetySample>(&topic)?;
//! outlet.publish(&SafetySample { seq: 1, ..SafetySample::default() });
//! assert_eq!(inlet.receive().map(|s| s.seq), Some(1));
//! assert_eq!(Role::parse("slave-ik"), Some(Role::SlaveIk));
//! # Ok::<(), microhand_runtime::transport::TransportError>(())
//! ```

pub mod clock;
pub mod events;
pub mod latency;
pub mod log;
pub mod process;
pub mod role;
pub mod run;
pub mod stage;
pub mod transport;
pub mod waiter;

pub use clock::{Clock, FakeClock, Monotonic};
pub use role::{CpuClass, Role};
pub use run::{
    Executor, Options, RunError, Runner, Task, close_events, open_events, run_process,
    started_event,
};
pub use stage::{Emit, Io, IoError, Latest, Pacing, Published, SideInputs, Stage, StdIo};
pub use transport::{Inlet, Outlet, Topic, Transport, TransportError};
pub use waiter::Waiter;
