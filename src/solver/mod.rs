//! Solvers of MODEL.md §3–4 and the result of §6.
//!
//! Entry point: [`solve`]. Every iterative algorithm is split argmin-style into a *step*
//! (one outer iteration, [`Ascent::step`]), the *loop* ([`drive`]: stopping rules, cancellation,
//! time limit) and the *observer* ([`Observer`]: progress reporting). The service drives jobs
//! through exactly this API; nothing here depends on the service.
//!
//! Layout: [`iterate`] (the step/loop/observer framework), [`result`] (the result document),
//! [`parallel`] (threads for independent work), [`solve`] (the entry point, where the per-slot
//! problem of [`slot`] is chosen), [`report`] (solution → result), then one block per file,
//! its math on top. [`conic`] is the only door to Clarabel.

pub mod ao;
pub mod ao_multi;
pub mod baselines;
pub mod beam;
pub mod bound;
pub mod conic;
pub mod crb;
pub mod joint;
pub mod kind;
pub mod metrics;
pub mod multi;
pub mod receive;
pub mod region;
pub mod robust;
pub mod sca;
pub mod slot;
pub mod split_beam;
pub mod stream;
pub mod schedule;
pub mod trajectory;
pub mod iterate;
pub mod parallel;
pub mod report;
pub mod result;
pub mod solve;

pub use self::iterate::{drive, Ascent, Control, IterationRecord, NoObserver, Observer, StepOutcome};
pub use self::parallel::{for_each_parallel, parallel_map, RepeatedStep};
pub use self::result::*;
pub use self::solve::{joint_starts_alone, solve, solve_system};
pub(crate) use self::slot::zero_transmissions;
pub(crate) use self::solve::target_beam;
