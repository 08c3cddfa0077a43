//! An episode held for one mutating request (step, rollback, finish, delete), wherever it lives.
//!
//! In memory (the default) that is the episode's lock. With the shared state it is also the
//! episode's lease there, and a copy here that matches the shared record: an episode this replica
//! has not served, or that another replica has advanced since, is loaded and its frames are
//! encoded again (`docs/deployment.md#how-a-replica-finds-an-episode`). A held episode is
//! committed with [`Held::commit`] before its answer is sent; one dropped without a commit gives
//! its lease back and is left as the shared record has it.

use std::ops::{Deref, DerefMut};
use std::time::Instant;

use tokio::sync::OwnedMutexGuard;

use crate::cache::{CacheFull, CachedFrame};
use crate::episode::{Episode, EpisodeError};
use crate::shared::{Lease, Loaded, SharedError, SharedState};
use crate::state::AppState;
use crate::store::StoreError;
use crate::validate::{ValidationError, decode_step_image};
use crate::worker::{Job, WorkerError};

/// Why an episode could not be held.
#[derive(Debug, thiserror::Error)]
pub enum HoldError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Shared(#[from] SharedError),
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    #[error("encoding the episode's frames again")]
    Worker(#[from] WorkerError),
    #[error("encoding the episode's frames again")]
    Cache(#[from] CacheFull),
    #[error("decoding a frame of the shared state")]
    Task(#[source] tokio::task::JoinError),
    #[error("frame {index} of episode {id:?} in the shared state does not decode")]
    Frame {
        id: String,
        index: usize,
        #[source]
        source: ValidationError,
    },
}

/// The episode, locked here (and leased in the shared state).
#[derive(Debug)]
pub struct Held {
    episode: OwnedMutexGuard<Episode>,
    lease: Option<(SharedState, Lease)>,
}

impl Deref for Held {
    type Target = Episode;
    fn deref(&self) -> &Episode {
        &self.episode
    }
}

impl DerefMut for Held {
    fn deref_mut(&mut self) -> &mut Episode {
        &mut self.episode
    }
}

impl Held {
    /// Commits what the request changed to the shared state (nothing to do in memory). A copy
    /// whose commit is refused no longer matches the shared record, so it is dropped here; the
    /// request's answer must then not be sent.
    pub async fn commit(mut self, state: &AppState) -> Result<(), HoldError> {
        let Some((shared, lease)) = self.lease.take() else {
            return Ok(());
        };
        // An episode held under a lease is a shared one, whose changes are journaled.
        let Some(changes) = self.episode.changes() else {
            shared.release(&lease).await?;
            return Ok(());
        };
        match shared.commit(&lease, &changes).await {
            Ok(version) => {
                self.episode.set_version(version);
                Ok(())
            }
            Err(e) => {
                state.episodes.forget(self.episode.id());
                // A commit that did not get through may still have been applied (Redis answered
                // after the timeout): the copy is unknown, so it goes; the lease lapses if held.
                let _ = shared.release(&lease).await;
                Err(e.into())
            }
        }
    }

    /// Gives the lease back now, before the answer goes out (a request that changed nothing, such
    /// as a replayed step, whose client may send its next request at once). A lease that cannot be
    /// given back lapses on its own.
    pub async fn release(mut self) {
        if let Some((shared, lease)) = self.lease.take()
            && let Err(e) = shared.release(&lease).await
        {
            tracing::warn!(episode = %self.episode.id(), "giving the lease back: {e}");
        }
    }

    /// Deletes the episode from the shared state (its log is written out first by the caller).
    pub async fn delete_shared(mut self) -> Result<(), HoldError> {
        if let Some((shared, lease)) = self.lease.take() {
            shared.delete(&lease).await?;
        }
        Ok(())
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        if let Some((shared, lease)) = self.lease.take() {
            shared.release_later(lease);
        }
    }
}

/// Holds episode `id` for a mutating request that must be done by `deadline`.
pub async fn hold(state: &AppState, id: &str, deadline: Instant) -> Result<Held, HoldError> {
    let Some(shared) = &state.shared else {
        return Ok(Held {
            episode: state.episodes.lock(id)?,
            lease: None,
        });
    };
    let local = match state.episodes.lock(id) {
        Ok(guard) => Some(guard),
        Err(StoreError::NotFound(_)) => None,
        Err(e) => return Err(e.into()),
    };
    let lease = match shared.acquire(id).await {
        Ok(lease) => lease,
        Err(SharedError::NotFound(id)) => {
            // Deleted or expired elsewhere: the copy here is gone too.
            drop(local);
            state.episodes.forget(&id);
            return Err(SharedError::NotFound(id).into());
        }
        Err(e) => return Err(e.into()),
    };
    if let Some(mut guard) = local {
        if guard.version() == lease.version {
            guard.touch();
            return Ok(Held {
                episode: guard,
                lease: Some((shared.clone(), lease)),
            });
        }
        let episode = load(state, shared, id, deadline).await;
        let episode = match episode {
            Ok(episode) => episode,
            Err(e) => {
                let _ = shared.release(&lease).await;
                return Err(e);
            }
        };
        *guard = episode;
        return Ok(Held {
            episode: guard,
            lease: Some((shared.clone(), lease)),
        });
    }
    let loaded = match load(state, shared, id, deadline).await {
        Ok(episode) => state
            .episodes
            .insert_loaded(episode)
            .map_err(HoldError::from),
        Err(e) => Err(e),
    };
    match loaded {
        Ok(guard) => Ok(Held {
            episode: guard,
            lease: Some((shared.clone(), lease)),
        }),
        Err(e) => {
            let _ = shared.release(&lease).await;
            Err(e)
        }
    }
}

/// The episode's view for `GET`: the copy here if it matches the shared record, else the shared
/// record itself (its frames counted, not encoded).
pub async fn view(
    state: &AppState,
    id: &str,
    deadline: Instant,
) -> Result<crate::api::EpisodeResponse, HoldError> {
    let local = async {
        let slot = state.episodes.get(id)?;
        let guard = tokio::time::timeout_at(deadline.into(), slot.lock_owned())
            .await
            .map_err(|_| WorkerError::DeadlineExceeded)?;
        Ok::<_, HoldError>(guard)
    };
    let Some(shared) = &state.shared else {
        let mut episode = local.await?;
        episode.touch();
        return Ok(episode.view());
    };
    let version = shared.version(id).await?;
    let Some(version) = version else {
        state.episodes.forget(id);
        return Err(SharedError::NotFound(id.into()).into());
    };
    if let Ok(mut episode) = local.await
        && episode.version() == version
    {
        episode.touch();
        return Ok(episode.view());
    }
    let Loaded {
        version,
        record,
        frames,
        trace,
    } = shared.load(id).await?;
    let episode = Episode::restore(
        id.into(),
        record,
        version,
        Vec::new(),
        trace,
        state.config.log_dir.as_deref(),
        Vec::new(),
    )?;
    let mut view = episode.view();
    view.frames = frames.len();
    Ok(view)
}

/// Posted frames of a loading episode encoded at once.
const LOAD_IN_FLIGHT: usize = 4;

/// One posted frame decoded and encoded again, its memory reserved.
async fn encode_posted(
    state: &AppState,
    id: &str,
    index: usize,
    frame: &crate::episode::PostedFrame,
    frame_bytes: usize,
    deadline: Instant,
) -> Result<CachedFrame, HoldError> {
    let limits = state.config.image_limits;
    let image_b64 = frame.image.clone();
    let image = tokio::task::spawn_blocking(move || decode_step_image(&image_b64, &limits))
        .await
        .map_err(HoldError::Task)?
        .map_err(|source| HoldError::Frame {
            id: id.into(),
            index,
            source,
        })?;
    let reservation = state.cache.reserve(frame_bytes)?;
    let out = state.worker.run(Job::Encode { image }, deadline).await?;
    Ok(reservation.hold(out.frame))
}

/// The episode as the shared state has it, its frames encoded again through the worker.
async fn load(
    state: &AppState,
    shared: &SharedState,
    id: &str,
    deadline: Instant,
) -> Result<Episode, HoldError> {
    let started = Instant::now();
    let Loaded {
        version,
        record,
        frames: posted,
        trace,
    } = shared.load(id).await?;
    let ready = state.ready().map_err(|_| WorkerError::Starting)?;
    let mut frames = Vec::with_capacity(posted.len());
    // A few frames in flight at once, so a batching worker encodes them together, yet few enough
    // to leave room in the queue for other robots' steps.
    for (chunk, group) in posted.chunks(LOAD_IN_FLIGHT).enumerate() {
        let encoded = group.iter().enumerate().map(|(k, frame)| {
            let index = chunk * LOAD_IN_FLIGHT + k;
            encode_posted(state, id, index, frame, ready.model.frame_bytes, deadline)
        });
        frames.extend(futures_util::future::try_join_all(encoded).await?);
    }
    let count = frames.len();
    let episode = Episode::restore(
        id.into(),
        record,
        version,
        frames,
        trace,
        state.config.log_dir.as_deref(),
        ready.all_heads(),
    )?;
    state.metrics.episodes_loaded.inc();
    tracing::info!(
        episode = %id, frames = count, version,
        ms = started.elapsed().as_secs_f64() * 1e3,
        "episode loaded from the shared state"
    );
    if state.events.get(id).is_none() {
        state.open_events(&episode.created());
    }
    Ok(episode)
}
