//! Control: the PID that tracks the scan line during a prescan, the triangle
//! reference, and the geometry of one scan line (its samples, halves and the phase
//! `u ∈ [−1, 1]` of the coefficient convention: README, Architecture).

pub mod line;
pub mod pid;
pub mod stability;

pub use line::{Half, LineError, ScanLine};
pub use pid::{Pid, PidGains, PidSchedule, SchedulePoint};
pub use stability::{LoopPlant, StabilityError, check_pid};
