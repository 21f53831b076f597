//! The DAQ protocol's server side (`proto/postfit/daq/v1/daq.proto`): the link model
//! that delays each message as a network would, and [`server`], the simulated scanner
//! behind the protocol. The host's end is [`crate::device::remote::RemoteScanner`];
//! the messages' conversions are [`crate::device::daq_wire`], which both use.

pub mod server;

use std::time::Duration;

use rand::{RngExt, SeedableRng};
use tokio::sync::mpsc;
use tokio::time::Instant;

pub use crate::device::daq_wire::*;

/// How a link delays each message: `latency ± jitter` (uniform), never reordered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkModel {
    /// The mean one-way delay.
    pub latency: Duration,
    /// The most a delay departs from the mean, either way.
    pub jitter: Duration,
    /// The jitter's seed.
    pub seed: u64,
}

impl LinkModel {
    /// No delay at all (loopback as it is).
    pub const NONE: Self = Self {
        latency: Duration::ZERO,
        jitter: Duration::ZERO,
        seed: 0,
    };

    /// Forwards what comes in on `rx` (each stamped when it was sent) to `deliver`,
    /// each at its send time plus the link's delay, in order; stops when `rx` closes
    /// or `deliver` says so.
    pub async fn carry<T>(
        self,
        mut rx: mpsc::UnboundedReceiver<(Instant, T)>,
        mut deliver: impl FnMut(T) -> bool,
    ) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(self.seed);
        let mut last = Instant::now();
        while let Some((sent, message)) = rx.recv().await {
            let delay = if self.latency.is_zero() && self.jitter.is_zero() {
                Duration::ZERO
            } else {
                let j = self.jitter.as_secs_f64() * rng.random_range(-1.0..=1.0);
                Duration::from_secs_f64((self.latency.as_secs_f64() + j).max(0.0))
            };
            let due = (sent + delay).max(last);
            last = due;
            if due > Instant::now() {
                tokio::time::sleep_until(due).await;
            }
            if !deliver(message) {
                return;
            }
        }
    }
}
