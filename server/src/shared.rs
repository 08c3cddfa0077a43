//! Episode state outside the process (`serve --state redis://HOST:PORT`), so that replicas behind a
//! load balancer can each carry on any episode (`docs/deployment.md`).
//!
//! Per episode, under keys that share the hash tag `{<episode id>}`:
//!
//! - `…:record`, a hash: `v`, the version, counted up by every commit, and `rec`, the
//!   [`EpisodeRecord`] as JSON (instruction, detector config and buffer, safe checkpoint, pending
//!   ban, step count, the last answer for `seq`);
//! - `…:frames`, the posted frames as posted, with their poses, oldest first;
//! - `…:trace`, the last `TRACE_CAP` trace events;
//! - `…:log`, the episode log's lines, when the server logs;
//! - `…:lease`, the token of the replica that holds the episode while it runs a request.
//!
//! A replica takes the lease (`SET NX PX`) before it changes an episode and commits with one Lua
//! script that checks the lease is still its own and the version still the one it loaded: so two
//! replicas never advance one episode at once, and a replica that stalled past its lease cannot
//! write over what another did meanwhile. Every key expires after the episode TTL without a commit.

use std::hash::{BuildHasher, RandomState};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use redis::aio::{ConnectionManager, ConnectionManagerConfig};
use redis::{RedisError, Script};

use crate::api::TraceEvent;
use crate::config::TRACE_CAP;
use crate::episode::{Changes, EpisodeRecord, PostedFrame};

/// Why the shared state did not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum SharedError {
    #[error("the shared episode state (`--state`) did not answer")]
    Unreachable(#[source] RedisError),
    #[error(
        "no episode {0:?} in the shared state (never created, deleted, or expired after its idle TTL)"
    )]
    NotFound(String),
    #[error(
        "episode {0:?} is held by another replica running a request on it; retry when it is done"
    )]
    Leased(String),
    #[error(
        "episode {0:?} changed in the shared state while this request ran (its lease lapsed); nothing was applied, retry"
    )]
    Conflict(String),
    #[error("the shared record of episode {id:?} is unreadable")]
    Corrupt {
        id: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("episode id {0:?} exists in the shared state already")]
    Exists(String),
}

impl From<RedisError> for SharedError {
    fn from(e: RedisError) -> Self {
        SharedError::Unreachable(e)
    }
}

/// Creates the record and the first lists unless the episode exists.
const CREATE: &str = r"
if redis.call('EXISTS', KEYS[1]) == 1 then return 0 end
redis.call('HSET', KEYS[1], 'v', 1, 'rec', ARGV[1])
local nt = tonumber(ARGV[3])
for i = 4, 3 + nt do redis.call('RPUSH', KEYS[2], ARGV[i]) end
for i = 4 + nt, #ARGV do redis.call('RPUSH', KEYS[3], ARGV[i]) end
for k = 1, 3 do redis.call('PEXPIRE', KEYS[k], ARGV[2]) end
return 1
";

/// The lease, and the version it was taken at; -1: no episode, -2: held by someone else.
const ACQUIRE: &str = r"
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
if not redis.call('SET', KEYS[2], ARGV[1], 'NX', 'PX', ARGV[2]) then return -2 end
return tonumber(redis.call('HGET', KEYS[1], 'v'))
";

/// Applies a commit if the lease is ours and the version unchanged, then gives the lease back.
/// Returns the new version; -2: the lease is not ours any more, -3: the version moved.
const COMMIT: &str = r"
if redis.call('GET', KEYS[5]) ~= ARGV[1] then return -2 end
if tonumber(redis.call('HGET', KEYS[1], 'v')) ~= tonumber(ARGV[2]) then return -3 end
local cut = tonumber(ARGV[4])
if cut == 0 then redis.call('DEL', KEYS[2]) elseif cut > 0 then redis.call('LTRIM', KEYS[2], 0, cut - 1) end
local nf, nt = tonumber(ARGV[7]), tonumber(ARGV[8])
local i = 9
for _ = 1, nf do redis.call('RPUSH', KEYS[2], ARGV[i]); i = i + 1 end
for _ = 1, nt do redis.call('RPUSH', KEYS[3], ARGV[i]); i = i + 1 end
if nt > 0 then redis.call('LTRIM', KEYS[3], -tonumber(ARGV[6]), -1) end
while i <= #ARGV do redis.call('RPUSH', KEYS[4], ARGV[i]); i = i + 1 end
local v = redis.call('HINCRBY', KEYS[1], 'v', 1)
redis.call('HSET', KEYS[1], 'rec', ARGV[3])
for k = 1, 4 do redis.call('PEXPIRE', KEYS[k], ARGV[5]) end
redis.call('DEL', KEYS[5])
return v
";

/// Gives a lease back if it is still ours.
const RELEASE: &str = r"
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
";

/// Deletes an episode if the lease is ours; -2 if not.
const DELETE: &str = r"
if redis.call('GET', KEYS[5]) ~= ARGV[1] then return -2 end
return redis.call('DEL', KEYS[1], KEYS[2], KEYS[3], KEYS[4], KEYS[5])
";

/// An episode as another replica left it.
#[derive(Debug)]
pub struct Loaded {
    pub version: u64,
    pub record: EpisodeRecord,
    pub frames: Vec<PostedFrame>,
    pub trace: Vec<TraceEvent>,
}

/// This replica's hold on one episode in the shared state.
#[derive(Debug)]
pub struct Lease {
    id: String,
    token: String,
    /// The version the lease was taken at.
    pub version: u64,
}

/// The connection to the shared state, cheap to clone.
#[derive(Clone)]
pub struct SharedState {
    con: ConnectionManager,
    scripts: Arc<Scripts>,
    /// How long a lease holds without its commit.
    lease: Duration,
    /// Keys of an episode not committed to this long expire.
    ttl: Duration,
    /// Makes this replica's lease tokens unique.
    replica: String,
    counter: Arc<AtomicU64>,
}

impl std::fmt::Debug for SharedState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SharedState")
            .field("lease", &self.lease)
            .field("ttl", &self.ttl)
            .field("replica", &self.replica)
            .finish_non_exhaustive()
    }
}

struct Scripts {
    create: Script,
    acquire: Script,
    commit: Script,
    release: Script,
    delete: Script,
}

fn key(id: &str, part: &str) -> String {
    format!("navheads:{{{id}}}:{part}")
}

fn keys(id: &str) -> [String; 5] {
    ["record", "frames", "trace", "log", "lease"].map(|part| key(id, part))
}

fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX).max(1)
}

fn json<T: serde::Serialize>(value: &T) -> String {
    // Records, frames and trace events hold strings, numbers and bools only: serialising cannot
    // fail.
    serde_json::to_string(value).unwrap_or_default()
}

impl SharedState {
    /// A client for `url` (`redis://HOST:PORT[/DB]`); it connects on first use and reconnects in
    /// the background, so a Redis that is down at start or later shows up as
    /// [`SharedError::Unreachable`] on the requests that need it, never as a failed start.
    pub fn new(url: &str, lease: Duration, ttl: Duration) -> Result<Self, RedisError> {
        let client = redis::Client::open(url)?;
        let config = ConnectionManagerConfig::new()
            .set_connection_timeout(Some(Duration::from_secs(1)))
            .set_response_timeout(Some(Duration::from_secs(2)))
            .set_number_of_retries(2)
            .set_max_delay(Duration::from_millis(500));
        let con = ConnectionManager::new_lazy_with_config(client, config)?;
        let since_epoch = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        let salt = RandomState::new().hash_one((since_epoch, std::process::id()));
        Ok(SharedState {
            con,
            scripts: Arc::new(Scripts {
                create: Script::new(CREATE),
                acquire: Script::new(ACQUIRE),
                commit: Script::new(COMMIT),
                release: Script::new(RELEASE),
                delete: Script::new(DELETE),
            }),
            lease,
            ttl,
            replica: format!("{salt:016x}"),
            counter: Arc::new(AtomicU64::new(0)),
        })
    }

    /// Whether Redis answers (`/readyz`).
    pub async fn ping(&self) -> Result<(), SharedError> {
        let mut con = self.con.clone();
        redis::cmd("PING").query_async::<String>(&mut con).await?;
        Ok(())
    }

    /// Stores a new episode: `changes` of its creation (the record, its first trace event, its
    /// log header).
    pub async fn create(&self, id: &str, changes: Changes) -> Result<(), SharedError> {
        let [record, _, trace, log, _] = keys(id);
        let mut con = self.con.clone();
        let mut call = self.scripts.create.prepare_invoke();
        call.key(record).key(trace).key(log);
        call.arg(json(&changes.record))
            .arg(millis(self.ttl))
            .arg(changes.trace.len());
        for event in &changes.trace {
            call.arg(json(event));
        }
        for line in &changes.log_lines {
            call.arg(line);
        }
        match call.invoke_async::<i64>(&mut con).await? {
            1 => Ok(()),
            _ => Err(SharedError::Exists(id.into())),
        }
    }

    /// Takes the episode's lease for one request.
    pub async fn acquire(&self, id: &str) -> Result<Lease, SharedError> {
        let [record, _, _, _, lease] = keys(id);
        let token = format!(
            "{}-{}",
            self.replica,
            self.counter.fetch_add(1, Ordering::Relaxed)
        );
        let mut con = self.con.clone();
        let got: i64 = self
            .scripts
            .acquire
            .key(record)
            .key(lease)
            .arg(&token)
            .arg(millis(self.lease))
            .invoke_async(&mut con)
            .await?;
        match got {
            -1 => Err(SharedError::NotFound(id.into())),
            -2 => Err(SharedError::Leased(id.into())),
            v => Ok(Lease {
                id: id.into(),
                token,
                version: u64::try_from(v).unwrap_or(0),
            }),
        }
    }

    /// The episode's version, if it exists.
    pub async fn version(&self, id: &str) -> Result<Option<u64>, SharedError> {
        let mut con = self.con.clone();
        Ok(redis::cmd("HGET")
            .arg(key(id, "record"))
            .arg("v")
            .query_async(&mut con)
            .await?)
    }

    /// Everything of the episode, read in one transaction.
    pub async fn load(&self, id: &str) -> Result<Loaded, SharedError> {
        let [record, frames, trace, _, _] = keys(id);
        let mut con = self.con.clone();
        let (version, rec, frames, trace): (Option<u64>, Option<String>, Vec<String>, Vec<String>) =
            redis::pipe()
                .atomic()
                .cmd("HGET")
                .arg(&record)
                .arg("v")
                .cmd("HGET")
                .arg(&record)
                .arg("rec")
                .cmd("LRANGE")
                .arg(&frames)
                .arg(0)
                .arg(-1)
                .cmd("LRANGE")
                .arg(&trace)
                .arg(0)
                .arg(-1)
                .query_async(&mut con)
                .await?;
        let (Some(version), Some(rec)) = (version, rec) else {
            return Err(SharedError::NotFound(id.into()));
        };
        let corrupt = |source| SharedError::Corrupt {
            id: id.into(),
            source,
        };
        Ok(Loaded {
            version,
            record: serde_json::from_str(&rec).map_err(corrupt)?,
            frames: frames
                .iter()
                .map(|f| serde_json::from_str(f))
                .collect::<Result<_, _>>()
                .map_err(corrupt)?,
            trace: trace
                .iter()
                .map(|e| serde_json::from_str(e))
                .collect::<Result<_, _>>()
                .map_err(corrupt)?,
        })
    }

    /// Commits `changes` under `lease` and gives the lease back; the new version.
    pub async fn commit(&self, lease: &Lease, changes: &Changes) -> Result<u64, SharedError> {
        let [record, frames, trace, log, lease_key] = keys(&lease.id);
        let mut con = self.con.clone();
        let mut call = self.scripts.commit.prepare_invoke();
        call.key(record)
            .key(frames)
            .key(trace)
            .key(log)
            .key(lease_key);
        call.arg(&lease.token)
            .arg(lease.version)
            .arg(json(&changes.record))
            .arg(changes.truncate_frames.map_or(-1, |n| n as i64))
            .arg(millis(self.ttl))
            .arg(TRACE_CAP)
            .arg(changes.frames.len())
            .arg(changes.trace.len());
        for frame in &changes.frames {
            call.arg(json(frame));
        }
        for event in &changes.trace {
            call.arg(json(event));
        }
        for line in &changes.log_lines {
            call.arg(line);
        }
        match call.invoke_async::<i64>(&mut con).await? {
            v if v > 0 => Ok(v as u64),
            _ => Err(SharedError::Conflict(lease.id.clone())),
        }
    }

    /// Gives a lease back without a commit (the request failed or changed nothing).
    pub async fn release(&self, lease: &Lease) -> Result<(), SharedError> {
        let mut con = self.con.clone();
        self.scripts
            .release
            .key(key(&lease.id, "lease"))
            .arg(&lease.token)
            .invoke_async::<i64>(&mut con)
            .await?;
        Ok(())
    }

    /// Deletes the episode's keys under `lease`.
    pub async fn delete(&self, lease: &Lease) -> Result<(), SharedError> {
        let mut con = self.con.clone();
        let mut call = self.scripts.delete.prepare_invoke();
        for k in keys(&lease.id) {
            call.key(k);
        }
        match call.arg(&lease.token).invoke_async::<i64>(&mut con).await? {
            -2 => Err(SharedError::Conflict(lease.id.clone())),
            _ => Ok(()),
        }
    }

    /// Writes the episode's whole log, as committed, to `path` (which must not exist: a log never
    /// replaces another's). Returns the path.
    pub async fn write_log(&self, id: &str, path: &Path) -> Result<(), LogWriteError> {
        let mut con = self.con.clone();
        let lines: Vec<String> = redis::cmd("LRANGE")
            .arg(key(id, "log"))
            .arg(0)
            .arg(-1)
            .query_async(&mut con)
            .await
            .map_err(|e| LogWriteError::Shared(SharedError::Unreachable(e)))?;
        let mut text = lines.join("\n");
        text.push('\n');
        let path = path.to_path_buf();
        tokio::task::spawn_blocking(move || {
            use std::io::Write;
            let mut file = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)?;
            file.write_all(text.as_bytes())?;
            file.sync_all()
        })
        .await
        .map_err(|e| LogWriteError::Io(std::io::Error::other(e)))?
        .map_err(LogWriteError::Io)
    }

    /// Hands a lease back in the background (a request that ends without a commit).
    pub fn release_later(&self, lease: Lease) {
        let shared = self.clone();
        tokio::spawn(async move {
            if let Err(e) = shared.release(&lease).await {
                // It lapses on its own after the lease time.
                tracing::warn!(episode = %lease.id, "giving the lease back: {e}");
            }
        });
    }
}

/// Why a shared episode's log could not be written out.
#[derive(Debug, thiserror::Error)]
pub enum LogWriteError {
    #[error(transparent)]
    Shared(SharedError),
    #[error("writing the log file")]
    Io(#[source] std::io::Error),
}
