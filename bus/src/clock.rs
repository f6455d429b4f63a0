//! Clocks injected into the plant loop, so lockstep and real-time share one
//! code path and tests control time.
//!
//! - [`SimClock`]: simulated time; sleeping jumps to the deadline at once.
//!   Lockstep's default: `t_secs` is exactly `step · dt`.
//! - [`WallClock`]: tokio's monotonic clock. Real-time's default.
//! - [`ManualClock`]: time moves only when the owner advances it (tests).

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;
use tokio::sync::watch;

/// A boxed sleep future.
pub type Sleep<'a> = Pin<Box<dyn Future<Output = ()> + Send + 'a>>;

/// A monotonic clock, measured from an arbitrary origin.
pub trait Clock: Send + Sync + std::fmt::Debug {
    /// The current time since the clock's origin.
    fn now(&self) -> Duration;
    /// Resolves once `now() >= deadline`. Must be cancel-safe.
    fn sleep_until(&self, deadline: Duration) -> Sleep<'_>;
}

/// Simulated time: `sleep_until` advances the time to the deadline and
/// returns at once; time never goes backwards.
#[derive(Debug, Default, Clone)]
pub struct SimClock {
    now: Arc<Mutex<Duration>>,
}

impl SimClock {
    /// A simulated clock at time zero.
    pub fn new() -> Self {
        Self::default()
    }
}

impl Clock for SimClock {
    fn now(&self) -> Duration {
        *self.now.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn sleep_until(&self, deadline: Duration) -> Sleep<'_> {
        let mut now = self.now.lock().unwrap_or_else(PoisonError::into_inner);
        if *now < deadline {
            *now = deadline;
        }
        Box::pin(std::future::ready(()))
    }
}

/// Wall-clock time from tokio's monotonic clock, origin at creation.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    origin: tokio::time::Instant,
}

impl WallClock {
    /// A wall clock whose origin is now.
    pub fn new() -> Self {
        WallClock {
            origin: tokio::time::Instant::now(),
        }
    }
}

impl Default for WallClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for WallClock {
    fn now(&self) -> Duration {
        self.origin.elapsed()
    }

    fn sleep_until(&self, deadline: Duration) -> Sleep<'_> {
        Box::pin(tokio::time::sleep_until(self.origin + deadline))
    }
}

/// A clock that only moves when told to. Clones share the same time, so a
/// test keeps one clone and hands another to the plant loop.
#[derive(Debug, Clone)]
pub struct ManualClock {
    now: Arc<watch::Sender<Duration>>,
}

impl ManualClock {
    /// A manual clock at time zero.
    pub fn new() -> Self {
        ManualClock {
            now: Arc::new(watch::Sender::new(Duration::ZERO)),
        }
    }

    /// Moves the time forward by `by`.
    pub fn advance(&self, by: Duration) {
        self.now.send_modify(|t| *t += by);
    }

    /// Moves the time to `to` (no-op if `to` is in the past).
    pub fn advance_to(&self, to: Duration) {
        self.now.send_modify(|t| {
            if *t < to {
                *t = to;
            }
        });
    }
}

impl Default for ManualClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Duration {
        *self.now.borrow()
    }

    fn sleep_until(&self, deadline: Duration) -> Sleep<'_> {
        let mut rx = self.now.subscribe();
        Box::pin(async move {
            // The sender lives as long as `self`, so this only returns
            // once the deadline is reached.
            let _ = rx.wait_for(|t| *t >= deadline).await;
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread")]
    async fn sim_clock_jumps_and_never_goes_back() {
        let c = SimClock::new();
        c.sleep_until(Duration::from_millis(500)).await;
        assert_eq!(c.now(), Duration::from_millis(500));
        c.sleep_until(Duration::from_millis(100)).await;
        assert_eq!(c.now(), Duration::from_millis(500));
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn manual_clock_wakes_sleepers_on_advance() {
        let c = ManualClock::new();
        let sleeper = c.clone();
        let task = tokio::spawn(async move {
            sleeper.sleep_until(Duration::from_secs(2)).await;
            sleeper.now()
        });
        c.advance(Duration::from_secs(1));
        tokio::task::yield_now().await;
        assert!(!task.is_finished());
        c.advance_to(Duration::from_secs(3));
        let woke_at = tokio::time::timeout(Duration::from_secs(5), task)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(woke_at, Duration::from_secs(3));
        // Already past: returns at once.
        tokio::time::timeout(
            Duration::from_secs(5),
            c.sleep_until(Duration::from_secs(1)),
        )
        .await
        .unwrap();
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn wall_clock_sleeps() {
        let c = WallClock::new();
        c.sleep_until(Duration::from_millis(20)).await;
        assert!(c.now() >= Duration::from_millis(20));
    }
}
