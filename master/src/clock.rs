//! Time as the schedulers see it: seconds since the run started, from the wall clock or from a virtual
//! clock that a simulation advances by each job's measured work.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

pub trait Clock: Send + Sync {
    /// Seconds since the run's start.
    fn now(&self) -> f64;
}

/// Real time since construction.
#[derive(Debug, Clone)]
pub struct WallClock {
    start: Instant,
}

impl WallClock {
    pub fn new() -> Self {
        WallClock {
            start: Instant::now(),
        }
    }

    /// A clock whose run started `elapsed` seconds ago (a resumed run).
    pub fn started_ago(elapsed: f64) -> Self {
        let now = Instant::now();
        WallClock {
            start: now
                .checked_sub(std::time::Duration::from_secs_f64(elapsed.max(0.0)))
                .unwrap_or(now),
        }
    }
}

impl Default for WallClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for WallClock {
    fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}

/// A clock that moves only when told to; shared between the simulation and the scheduler.
#[derive(Debug, Clone, Default)]
pub struct VirtualClock {
    bits: Arc<AtomicU64>,
}

impl VirtualClock {
    pub fn new() -> Self {
        VirtualClock {
            bits: Arc::new(AtomicU64::new(0f64.to_bits())),
        }
    }

    /// Moves the clock to `t` (never backwards).
    pub fn advance_to(&self, t: f64) {
        let cur = f64::from_bits(self.bits.load(Ordering::Acquire));
        if t > cur {
            self.bits.store(t.to_bits(), Ordering::Release);
        }
    }
}

impl Clock for VirtualClock {
    fn now(&self) -> f64 {
        f64::from_bits(self.bits.load(Ordering::Acquire))
    }
}
