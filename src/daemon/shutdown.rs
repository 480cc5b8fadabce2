//! One shutdown token for the whole daemon: a [`CancellationToken`] (is a
//! stop requested, and a future that resolves when it is) with the drain
//! deadline the request came with. A normal end (the cycle limit) does not
//! use it: then every stage finishes its work, with no deadline.

use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;

/// Cloned into every stage; see the module docs.
#[derive(Debug, Clone, Default)]
pub struct Shutdown {
    token: CancellationToken,
    deadline: Arc<OnceLock<Instant>>,
}

impl Shutdown {
    pub fn new() -> Self {
        Self::default()
    }

    /// Requests a stop; the stages have `drain` to write what they hold.
    /// The first request's deadline holds.
    pub fn request(&self, drain: Duration) {
        let _ = self.deadline.set(Instant::now() + drain);
        self.token.cancel();
    }

    pub fn is_requested(&self) -> bool {
        self.token.is_cancelled()
    }

    /// Resolves once a stop is requested.
    pub async fn requested(&self) {
        self.token.cancelled().await
    }

    /// When the stages must be done; `None` while no stop is requested.
    pub fn deadline(&self) -> Option<Instant> {
        self.deadline.get().copied()
    }

    /// True when a stop was requested and its drain time is over.
    pub fn past_deadline(&self, now: Instant) -> bool {
        self.deadline().is_some_and(|d| now >= d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_request_cancels_and_carries_the_first_deadline() {
        let s = Shutdown::new();
        assert!(!s.is_requested());
        assert_eq!(s.deadline(), None);
        assert!(!s.past_deadline(Instant::now() + Duration::from_secs(3600)));
        let clone = s.clone();
        let waiter = tokio::spawn(async move { clone.requested().await });
        s.request(Duration::from_secs(10));
        waiter.await.unwrap();
        let first = s.deadline().unwrap();
        s.request(Duration::ZERO);
        assert_eq!(s.deadline(), Some(first));
        assert!(!s.past_deadline(first - Duration::from_millis(1)));
        assert!(s.past_deadline(first));
    }
}
