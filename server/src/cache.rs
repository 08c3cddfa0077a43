//! The per-episode frame-feature cache and the memory budget all episodes share.
//!
//! Each episode keeps its frames' projector outputs (`[196, hidden]` on the model's device), so a
//! step encodes only its new frame. At the 8B shapes a frame is 196 × 4096 × 2 bytes (bf16) =
//! 1,605,632 bytes ≈ 1.53 MiB; the tiny model's is a few KiB. Memory is reserved *before* a frame
//! is encoded (a full budget refuses the step before any work) and released when the frame is
//! dropped — by a rollback, finish, delete or idle eviction — through RAII, so no path can leak it.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use navheads_model::FrameFeatures;
use prometheus_client::metrics::gauge::Gauge;

/// A frame that does not fit the budget.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "the frame cache holds {used} of its {limit} bytes; a frame needs {bytes} more \
     (finish or delete idle episodes, or raise `--cache-mib`)"
)]
pub struct CacheFull {
    pub used: usize,
    pub limit: usize,
    pub bytes: usize,
}

/// The shared budget: bytes and frames held by all episodes.
#[derive(Debug)]
pub struct FrameCache {
    limit: usize,
    used: AtomicUsize,
    frames: AtomicUsize,
    bytes_gauge: Gauge,
    frames_gauge: Gauge,
}

impl FrameCache {
    /// A budget of `limit` bytes, reported through the two gauges.
    pub fn new(limit: usize, bytes_gauge: Gauge, frames_gauge: Gauge) -> Arc<Self> {
        Arc::new(FrameCache {
            limit,
            used: AtomicUsize::new(0),
            frames: AtomicUsize::new(0),
            bytes_gauge,
            frames_gauge,
        })
    }

    /// Reserves room for one frame of `bytes`, or refuses (429 `cache_full`).
    pub fn reserve(self: &Arc<Self>, bytes: usize) -> Result<Reservation, CacheFull> {
        let granted = self
            .used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |used| {
                used.checked_add(bytes).filter(|total| *total <= self.limit)
            });
        match granted {
            Ok(_) => {
                let frames = self.frames.fetch_add(1, Ordering::AcqRel) + 1;
                self.publish(frames);
                Ok(Reservation {
                    cache: Arc::clone(self),
                    bytes,
                })
            }
            Err(used) => Err(CacheFull {
                used,
                limit: self.limit,
                bytes,
            }),
        }
    }

    /// Bytes held now.
    pub fn used(&self) -> usize {
        self.used.load(Ordering::Acquire)
    }

    /// Frames held now.
    #[cfg(test)]
    fn frames(&self) -> usize {
        self.frames.load(Ordering::Acquire)
    }

    fn release(&self, bytes: usize) {
        self.used.fetch_sub(bytes, Ordering::AcqRel);
        let frames = self.frames.fetch_sub(1, Ordering::AcqRel) - 1;
        self.publish(frames);
    }

    fn publish(&self, frames: usize) {
        self.frames_gauge
            .set(i64::try_from(frames).unwrap_or(i64::MAX));
        self.bytes_gauge
            .set(i64::try_from(self.used()).unwrap_or(i64::MAX));
    }
}

/// Room for one frame in the budget; given back when dropped.
#[derive(Debug)]
pub struct Reservation {
    cache: Arc<FrameCache>,
    bytes: usize,
}

impl Reservation {
    /// Binds the encoded frame to this reservation.
    pub fn hold(self, features: FrameFeatures) -> CachedFrame {
        CachedFrame {
            features,
            _reservation: self,
        }
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.cache.release(self.bytes);
    }
}

/// One cached frame of an episode's history.
#[derive(Debug)]
pub struct CachedFrame {
    features: FrameFeatures,
    _reservation: Reservation,
}

impl CachedFrame {
    /// The features (a cheap tensor handle clone).
    pub fn features(&self) -> FrameFeatures {
        self.features.clone()
    }

    /// Memory this frame holds in the budget.
    pub fn bytes(&self) -> usize {
        self._reservation.bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budget_refuses_past_the_limit_and_frees_on_drop() {
        let (bytes, frames) = (Gauge::default(), Gauge::default());
        let cache = FrameCache::new(1000, bytes.clone(), frames.clone());
        let a = cache.reserve(400).unwrap();
        let b = cache.reserve(600).unwrap();
        assert_eq!((cache.used(), cache.frames()), (1000, 2));
        assert_eq!((bytes.get(), frames.get()), (1000, 2));
        let err = cache.reserve(1).unwrap_err();
        assert_eq!(
            err,
            CacheFull {
                used: 1000,
                limit: 1000,
                bytes: 1
            }
        );
        assert!(
            err.to_string().contains("holds 1000 of its 1000 bytes"),
            "{err}"
        );
        drop(a);
        assert_eq!((cache.used(), cache.frames()), (600, 1));
        let c = cache.reserve(400).unwrap();
        assert_eq!(c.bytes, 400);
        drop((b, c));
        assert_eq!(
            (cache.used(), cache.frames(), bytes.get(), frames.get()),
            (0, 0, 0, 0)
        );
    }

    #[test]
    fn overflowing_request_is_refused() {
        let cache = FrameCache::new(usize::MAX, Gauge::default(), Gauge::default());
        let _a = cache.reserve(usize::MAX - 1).unwrap();
        assert!(cache.reserve(2).is_err());
    }
}
