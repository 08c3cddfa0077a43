//! The live episodes: ids, the episode limit, per-episode locking and idle eviction.
//!
//! Each episode sits behind its own async mutex. A step, rollback, finish or delete takes it with
//! `try_lock`: a second concurrent request on the same episode is answered 409 `episode_busy`
//! instead of racing or queueing behind the first. Reads (`GET`) wait for it.

use std::collections::HashMap;
use std::hash::{BuildHasher, RandomState};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::gauge::Gauge;
use tokio::sync::{Mutex as AsyncMutex, OwnedMutexGuard};

use crate::episode::{Episode, EpisodeError};

type Slot = Arc<AsyncMutex<Episode>>;

/// Why the store did not hand out an episode.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("no episode {0:?} (never created, deleted, or evicted after its idle TTL)")]
    NotFound(String),
    #[error("episode {0:?} is still processing another request; steps of one episode run in order")]
    Busy(String),
    #[error(
        "the server holds its limit of {0} live episodes (`--max-episodes`); finish or delete one"
    )]
    LimitExceeded(usize),
    #[error(transparent)]
    Episode(#[from] EpisodeError),
}

/// All episodes of the server.
#[derive(Debug)]
pub struct EpisodeStore {
    episodes: Mutex<HashMap<String, Slot>>,
    max: usize,
    ttl: Duration,
    ids: EpisodeIds,
    active: Gauge,
    evicted: Counter,
}

/// Ids are `ep-<start time, hex seconds>-<salt>-<counter>`: sortable by start, safe as file names,
/// and unique across restarts of one log folder. The random salt is what keeps a server restarted
/// within the same second from reusing its predecessor's ids, and so its log files.
#[derive(Debug)]
struct EpisodeIds {
    prefix: String,
    counter: AtomicU64,
}

impl EpisodeIds {
    fn new() -> Self {
        let since_epoch = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        // RandomState is keyed from the OS's entropy, so the salt differs between instances even
        // within one process and one clock tick.
        let salt = RandomState::new().hash_one((since_epoch, std::process::id())) as u32;
        EpisodeIds {
            prefix: format!("ep-{:x}-{salt:08x}", since_epoch.as_secs()),
            counter: AtomicU64::new(0),
        }
    }

    fn next(&self) -> String {
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        format!("{}-{n:06}", self.prefix)
    }
}

impl EpisodeStore {
    pub fn new(max: usize, ttl: Duration, active: Gauge, evicted: Counter) -> Self {
        EpisodeStore {
            episodes: Mutex::new(HashMap::new()),
            max,
            ttl,
            ids: EpisodeIds::new(),
            active,
            evicted,
        }
    }

    fn map(&self) -> std::sync::MutexGuard<'_, HashMap<String, Slot>> {
        // A panic while holding this lock leaves only a map of Arcs behind: still consistent.
        self.episodes
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Creates an episode with a fresh id. When the store is full, idle episodes are evicted and
    /// then the oldest finished one is dropped; if that frees nothing, [`StoreError::LimitExceeded`].
    pub fn create(
        &self,
        build: impl FnOnce(String) -> Result<Episode, EpisodeError>,
    ) -> Result<Slot, StoreError> {
        let mut map = self.map();
        if map.len() >= self.max {
            self.evict_locked(&mut map, Instant::now());
        }
        if map.len() >= self.max {
            let oldest_finished = map
                .iter()
                .filter_map(|(id, slot)| {
                    slot.try_lock()
                        .ok()
                        .filter(|ep| ep.is_finished())
                        .map(|ep| (ep.last_used(), id.clone()))
                })
                .min();
            if let Some((_, id)) = oldest_finished {
                map.remove(&id);
            }
        }
        if map.len() >= self.max {
            return Err(StoreError::LimitExceeded(self.max));
        }
        let id = self.ids.next();
        let slot = Arc::new(AsyncMutex::new(build(id.clone())?));
        map.insert(id, Arc::clone(&slot));
        self.active.set(map.len() as i64);
        Ok(slot)
    }

    /// A fresh id, for an episode that goes to the shared state rather than into this store.
    pub fn new_id(&self) -> String {
        self.ids.next()
    }

    /// Holds a copy of an episode loaded from the shared state, locked for the request that loaded
    /// it; it replaces any older copy. A full store first drops its least recently used idle
    /// copies (the shared state keeps them); only if every one is busy is the load refused.
    pub fn insert_loaded(&self, episode: Episode) -> Result<OwnedMutexGuard<Episode>, StoreError> {
        let mut map = self.map();
        map.remove(episode.id());
        while map.len() >= self.max {
            let idle = map
                .iter()
                .filter_map(|(id, slot)| {
                    slot.try_lock().ok().map(|ep| (ep.last_used(), id.clone()))
                })
                .min();
            let Some((_, id)) = idle else {
                return Err(StoreError::LimitExceeded(self.max));
            };
            map.remove(&id);
        }
        let id = episode.id().to_string();
        let slot = Arc::new(AsyncMutex::new(episode));
        let guard = Arc::clone(&slot)
            .try_lock_owned()
            .map_err(|_| StoreError::Busy(id.clone()))?;
        map.insert(id, slot);
        self.active.set(map.len() as i64);
        Ok(guard)
    }

    /// Drops this process's copy of an episode (the shared state's is the one that counts).
    pub fn forget(&self, id: &str) {
        let mut map = self.map();
        map.remove(id);
        self.active.set(map.len() as i64);
    }

    /// The episode.
    pub fn get(&self, id: &str) -> Result<Slot, StoreError> {
        self.map()
            .get(id)
            .cloned()
            .ok_or_else(|| StoreError::NotFound(id.into()))
    }

    /// Whether the store holds the episode.
    pub fn holds(&self, id: &str) -> bool {
        self.map().contains_key(id)
    }

    /// The episode locked for a mutating request: not found, or busy if another request holds it.
    pub fn lock(&self, id: &str) -> Result<OwnedMutexGuard<Episode>, StoreError> {
        let slot = self.get(id)?;
        let mut guard = slot
            .try_lock_owned()
            .map_err(|_| StoreError::Busy(id.into()))?;
        guard.touch();
        Ok(guard)
    }

    /// Removes an episode (not found, or busy) and closes it.
    pub fn delete(&self, id: &str) -> Result<Option<String>, StoreError> {
        let mut guard = self.lock(id)?;
        let mut map = self.map();
        map.remove(id);
        self.active.set(map.len() as i64);
        Ok(guard.close())
    }

    /// Evicts every episode idle longer than the TTL (busy ones are in use, so not idle); returns
    /// how many went.
    pub fn evict_idle(&self) -> usize {
        let mut map = self.map();
        self.evict_locked(&mut map, Instant::now())
    }

    fn evict_locked(&self, map: &mut HashMap<String, Slot>, now: Instant) -> usize {
        let mut gone = Vec::new();
        for (id, slot) in map.iter() {
            if let Ok(mut ep) = slot.try_lock()
                && now.duration_since(ep.last_used()) >= self.ttl
            {
                if let Some(e) = ep.close() {
                    tracing::error!(episode = %id, "closing the log of an evicted episode: {e}");
                }
                gone.push(id.clone());
            }
        }
        for id in &gone {
            map.remove(id);
            tracing::info!(episode = %id, "evicted after {:?} idle", self.ttl);
        }
        self.evicted.inc_by(gone.len() as u64);
        self.active.set(map.len() as i64);
        gone.len()
    }

    /// Closes every episode (shutdown): frames freed, logs closed, sidecars assembled.
    pub async fn close_all(&self) {
        let slots: Vec<(String, Slot)> = self.map().drain().collect();
        self.active.set(0);
        for (id, slot) in slots {
            if let Some(e) = slot.lock().await.close() {
                tracing::error!(episode = %id, "closing the log at shutdown: {e}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_restarted_server_does_not_reuse_ids() {
        // Back to back, as a restart within one second: the first ids must differ.
        let firsts: std::collections::HashSet<String> =
            (0..64).map(|_| EpisodeIds::new().next()).collect();
        assert_eq!(firsts.len(), 64);
    }

    #[test]
    fn ids_of_one_server_count_up_and_are_file_names() {
        let ids = EpisodeIds::new();
        let a = ids.next();
        let b = ids.next();
        assert!(a < b, "{a} !< {b}");
        assert!(a.ends_with("-000000") && b.ends_with("-000001"));
        assert!(
            a.chars().all(|c| c.is_ascii_alphanumeric() || c == '-'),
            "{a}"
        );
    }
}
