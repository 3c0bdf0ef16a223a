//! The Redis job store and queue, shared by every replica of a deployment: api replicas submit
//! and read, worker replicas claim and run, any replica answers for any job. Each state change
//! is one Lua script ([`scripts`]); change notifications travel on a pub/sub channel; a worker
//! that stops answering loses its jobs to another after `store.visibility_timeout_s`.

pub mod codec;
mod scripts;
pub mod worker;

use crate::error::{Error, ErrorCode, Result};
use crate::job::{JobId, JobOutput, JobRecord, JobStage, JobStatus, JobSummary, Progress, missing, no_batch};
use crate::models::Capabilities;
use crate::request::ImageName;
use redis::AsyncCommands;
use redis::aio::{ConnectionManager, ConnectionManagerConfig};
use scripts::{Op, Scripts};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use tokio::sync::watch;

/// How the shared store is reached and how long things live in it.
#[derive(Debug, Clone)]
pub struct SharedStoreConfig {
    pub url: String,
    pub key_prefix: String,
    pub visibility_timeout: Duration,
    pub max_attempts: u32,
    pub queue_capacity: usize,
    pub result_ttl: Duration,
}

/// A finished job's tombstone outlives it this long, so its id answers 410 instead of 404.
const TOMBSTONE_TTL: Duration = Duration::from_secs(7 * 24 * 3600);
/// How often notifications are re-sent to local watchers regardless of pub/sub, so a missed
/// message (a reconnect) delays a waiter by at most this long.
const WATCH_TICK: Duration = Duration::from_secs(1);
/// Commands that take longer than this fail as `store_unavailable`.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(3);

pub struct SharedStore {
    conn: ConnectionManager,
    scripts: Scripts,
    cfg: SharedStoreConfig,
    /// The URL with any password masked, for messages.
    shown_url: String,
    watchers: Arc<Mutex<HashMap<JobId, watch::Sender<u64>>>>,
    /// The last health probe's answer (readiness, submissions).
    reachable: AtomicBool,
}

fn ms_to_time(ms: u64) -> SystemTime {
    UNIX_EPOCH + Duration::from_millis(ms)
}

/// The fields of a job hash a view needs (never the input or the images).
const VIEW_FIELDS: [&str; 11] = [
    "status", "progress", "created", "started", "finished", "error", "batch", "attempts", "summary",
    "output", "worker",
];

impl SharedStore {
    /// Connect lazily: a Redis that is down at start is not an error (the replica starts, says
    /// it is not ready, and recovers by itself); a URL that cannot be parsed is.
    pub fn connect(cfg: SharedStoreConfig) -> Result<Arc<SharedStore>> {
        let shown_url = crate::config::mask_password(&cfg.url);
        let bad_url = |e: redis::RedisError| {
            Error::new(
                ErrorCode::InvalidArgument,
                format!("store.url = {shown_url:?} is not a Redis URL: {e}"),
            )
            .with("field", "store.url")
            .with("value", shown_url.clone())
        };
        let client = redis::Client::open(cfg.url.as_str()).map_err(bad_url)?;
        let manager_config = || {
            ConnectionManagerConfig::new()
                .set_connection_timeout(Some(COMMAND_TIMEOUT))
                .set_response_timeout(Some(COMMAND_TIMEOUT))
                .set_number_of_retries(1)
                .set_max_delay(Duration::from_millis(500))
        };
        let conn =
            ConnectionManager::new_lazy_with_config(client.clone(), manager_config()).map_err(bad_url)?;
        let watchers: Arc<Mutex<HashMap<JobId, watch::Sender<u64>>>> = Arc::default();
        // Notifications: a RESP3 connection whose pushes go straight to the local watchers; the
        // manager subscribes again by itself after a reconnect.
        let info = redis::IntoConnectionInfo::into_connection_info(cfg.url.as_str()).map_err(bad_url)?;
        let resp3 = info
            .clone()
            .set_redis_settings(info.redis_settings().clone().set_protocol(redis::ProtocolVersion::RESP3));
        let push_client = redis::Client::open(resp3).map_err(bad_url)?;
        let sink = watchers.clone();
        let push_config =
            manager_config().set_automatic_resubscription().set_push_sender(move |push: redis::PushInfo| {
                if push.kind == redis::PushKind::Message
                    && let Some(redis::Value::BulkString(id)) = push.data.get(1)
                    && let Ok(id) = std::str::from_utf8(id)
                {
                    notify(&sink, Some(id));
                }
                Ok::<(), std::convert::Infallible>(())
            });
        let push_conn = ConnectionManager::new_lazy_with_config(push_client, push_config).map_err(bad_url)?;
        let store = Arc::new(SharedStore {
            conn,
            scripts: Scripts::new(),
            cfg,
            shown_url,
            watchers,
            reachable: AtomicBool::new(false),
        });
        tokio::spawn(keep_watching(Arc::downgrade(&store), push_conn));
        Ok(store)
    }

    fn key(&self, parts: &[&str]) -> String {
        let mut k = self.cfg.key_prefix.clone();
        for p in parts {
            k.push(':');
            k.push_str(p);
        }
        k
    }

    fn unavailable(&self, e: redis::RedisError) -> Error {
        // A full Redis answers: it is not unreachable, and the operator's knob is maxmemory.
        if e.code() == Some("OOM") {
            return Error::new(
                ErrorCode::StoreUnavailable,
                format!("the job store at {} is full (Redis maxmemory): {e}", self.shown_url),
            )
            .with("store", self.shown_url.clone());
        }
        self.reachable.store(false, Ordering::Release);
        Error::new(
            ErrorCode::StoreUnavailable,
            format!("the job store at {} cannot be reached: {e}", self.shown_url),
        )
        .with("store", self.shown_url.clone())
    }

    fn conn(&self) -> ConnectionManager {
        self.conn.clone()
    }

    pub fn capacity(&self) -> usize {
        self.cfg.queue_capacity
    }

    /// Ping Redis; the answer is what readiness reports until the next probe.
    pub async fn probe(&self) -> Result<()> {
        let r: redis::RedisResult<String> = redis::cmd("PING").query_async(&mut self.conn()).await;
        match r {
            Ok(_) => {
                self.reachable.store(true, Ordering::Release);
                Ok(())
            }
            Err(e) => Err(self.unavailable(e)),
        }
    }

    pub fn reachable(&self) -> bool {
        self.reachable.load(Ordering::Acquire)
    }

    async fn run<T: redis::FromRedisValue>(&self, op: Op, args: Vec<Vec<u8>>) -> Result<T> {
        let mut inv = self.scripts.get(op).prepare_invoke();
        inv.arg(&self.cfg.key_prefix);
        for a in args {
            inv.arg(a);
        }
        inv.invoke_async(&mut self.conn()).await.map_err(|e| self.unavailable(e))
    }

    /// Queue jobs, all or nothing. `Ok(Err(depth))` when they do not fit.
    pub async fn submit(
        &self,
        jobs: Vec<(JobId, Option<String>, JobSummary, Vec<u8>)>,
        batch: Option<&str>,
        queued: &Progress,
    ) -> Result<std::result::Result<usize, usize>> {
        let mut args = vec![
            arg(self.cfg.queue_capacity),
            arg(jobs.len()),
            arg(batch.unwrap_or("")),
            arg((self.cfg.result_ttl + TOMBSTONE_TTL).as_secs()),
            arg(json(queued)),
        ];
        for (id, key, summary, input) in jobs {
            args.push(arg(id));
            args.push(arg(key.unwrap_or_default()));
            args.push(arg(json(&summary)));
            args.push(input);
        }
        let (ok, depth): (u8, usize) = self.run(Op::Submit, args).await?;
        Ok(if ok == 1 { Ok(depth) } else { Err(depth) })
    }

    async fn gone(&self, id: &str) -> Result<bool> {
        self.conn().exists(self.key(&["gone", id])).await.map_err(|e| self.unavailable(e))
    }

    /// A job's record (404 unknown, 410 expired), without its input or images.
    pub async fn get(&self, id: &str) -> Result<JobRecord> {
        let mut cmd = redis::cmd("HMGET");
        cmd.arg(self.key(&["job", id])).arg(&VIEW_FIELDS[..]);
        let values: Vec<Option<Vec<u8>>> =
            cmd.query_async(&mut self.conn()).await.map_err(|e| self.unavailable(e))?;
        let field = |name: &str| -> Option<&[u8]> {
            VIEW_FIELDS.iter().position(|f| *f == name).and_then(|i| values.get(i)?.as_deref())
        };
        if field("status").is_none() {
            return Err(missing(id, self.gone(id).await?));
        }
        let text = |name: &str| field(name).and_then(|b| std::str::from_utf8(b).ok());
        let number = |name: &str| text(name).and_then(|t| t.parse::<u64>().ok());
        let status: JobStatus = text("status")
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| Error::internal(format!("job {id}: stored status is unreadable")))?;
        let required =
            |name: &str| field(name).ok_or_else(|| Error::internal(format!("job {id}: no stored {name}")));
        let output: Option<JobOutput> = field("output").map(|b| stored(id, "output", b)).transpose()?;
        Ok(JobRecord {
            id: id.to_string(),
            batch: text("batch").filter(|b| !b.is_empty()).map(str::to_string),
            status,
            progress: stored(id, "progress", required("progress")?)?,
            created: ms_to_time(number("created").unwrap_or(0)),
            started: number("started").map(ms_to_time),
            finished: number("finished").map(ms_to_time),
            summary: stored(id, "summary", required("summary")?)?,
            output: output.map(Arc::new),
            error: field("error").map(|b| stored(id, "error", b)).transpose()?,
            attempts: number("attempts").unwrap_or(0) as u32,
        })
    }

    pub async fn status(&self, id: &str) -> Result<JobStatus> {
        let s: Option<String> =
            self.conn().hget(self.key(&["job", id]), "status").await.map_err(|e| self.unavailable(e))?;
        match s {
            Some(s) => s.parse().map_err(|e: String| Error::internal(format!("job {id}: {e}"))),
            None => Err(missing(id, self.gone(id).await?)),
        }
    }

    /// One image's PNG bytes, when the job has it.
    pub async fn image(&self, id: &str, name: ImageName) -> Result<Option<Arc<Vec<u8>>>> {
        let png: Option<Vec<u8>> = self
            .conn()
            .hget(self.key(&["job", id]), format!("img:{name}"))
            .await
            .map_err(|e| self.unavailable(e))?;
        Ok(png.map(Arc::new))
    }

    /// The request a job was submitted with (the clouds, for `aligned.ply`, and for workers).
    pub async fn input(&self, id: &str) -> Result<crate::request::Request> {
        let bytes: Option<Vec<u8>> =
            self.conn().hget(self.key(&["job", id]), "input").await.map_err(|e| self.unavailable(e))?;
        match bytes {
            Some(b) => codec::decode(&b),
            None => Err(missing(id, self.gone(id).await?)),
        }
    }

    pub async fn batch(&self, id: &str) -> Result<Vec<JobId>> {
        let ids: Vec<JobId> =
            self.conn().lrange(self.key(&["batch", id]), 0, -1).await.map_err(|e| self.unavailable(e))?;
        if ids.is_empty() {
            return Err(no_batch(id));
        }
        Ok(ids)
    }

    /// Jobs ahead of `id` in the shared queue, while it waits.
    pub async fn position(&self, id: &str) -> Result<Option<usize>> {
        self.conn().zrank(self.key(&["queued"]), id).await.map_err(|e| self.unavailable(e))
    }

    pub async fn depth(&self) -> Result<usize> {
        self.conn().zcard(self.key(&["queued"])).await.map_err(|e| self.unavailable(e))
    }

    /// Jobs claimed by some worker and not finished.
    pub async fn in_flight(&self) -> Result<usize> {
        self.conn().zcard(self.key(&["inflight"])).await.map_err(|e| self.unavailable(e))
    }

    /// The moving average of seconds per job across the workers, and how many workers are live.
    pub async fn pace(&self) -> Result<(f64, usize)> {
        let secs: Option<f64> =
            self.conn().hget(self.key(&["stats"]), "job_seconds").await.map_err(|e| self.unavailable(e))?;
        let workers = self.live_workers().await?.len();
        Ok((secs.unwrap_or(0.5), workers))
    }

    /// Bytes Redis holds (its `used_memory`), for the results-memory gauge.
    pub async fn used_memory(&self) -> Result<usize> {
        let info: String = redis::cmd("INFO")
            .arg("memory")
            .query_async(&mut self.conn())
            .await
            .map_err(|e| self.unavailable(e))?;
        Ok(info
            .lines()
            .find_map(|l| l.strip_prefix("used_memory:"))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(0))
    }

    pub async fn cancel(&self, id: &str, reason: &str) -> Result<JobStatus> {
        let err = Error::new(ErrorCode::Canceled, format!("canceled: {reason}"));
        let answer: String = self
            .run(
                Op::Cancel,
                vec![
                    arg(id),
                    arg(self.cfg.result_ttl.as_secs().max(1)),
                    arg(TOMBSTONE_TTL.as_secs()),
                    arg(json(&err)),
                ],
            )
            .await?;
        match answer.as_str() {
            "gone" => Err(missing(id, true)),
            "unknown" => Err(missing(id, false)),
            s => s.parse().map_err(|e: String| Error::internal(e)),
        }
    }

    /// A receiver that wakes on every change of the job (pub/sub, and a tick as a safety net).
    pub async fn subscribe(&self, id: &str) -> Result<watch::Receiver<u64>> {
        self.status(id).await?;
        let mut w = self.watchers.lock().unwrap_or_else(|p| p.into_inner());
        Ok(w.entry(id.to_string()).or_insert_with(|| watch::channel(0).0).subscribe())
    }

    /// Workers' capabilities, as each last advertised them (within three visibility timeouts).
    pub async fn live_workers(&self) -> Result<Vec<Capabilities>> {
        let all: HashMap<String, String> =
            self.conn().hgetall(self.key(&["workers"])).await.map_err(|e| self.unavailable(e))?;
        let now = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default().as_millis() as u64;
        let fresh = 3 * self.cfg.visibility_timeout.as_millis().max(3000) as u64;
        Ok(all
            .values()
            .filter_map(|v| serde_json::from_str::<Advert>(v).ok())
            .filter(|a| now.saturating_sub(a.seen_ms) < fresh)
            .map(|a| a.capabilities)
            .collect())
    }
}

/// What a worker tells the api replicas about itself.
#[derive(serde::Serialize, serde::Deserialize)]
struct Advert {
    seen_ms: u64,
    capabilities: Capabilities,
}

/// A JSON field of a job hash.
fn stored<T: serde::de::DeserializeOwned>(id: &str, name: &str, bytes: &[u8]) -> Result<T> {
    serde_json::from_slice(bytes)
        .map_err(|e| Error::internal(format!("job {id}: stored field {name} is unreadable: {e}")))
}

fn json<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

/// One script argument's bytes.
fn arg(v: impl redis::ToRedisArgs) -> Vec<u8> {
    v.to_redis_args().pop().unwrap_or_default()
}

/// Wake the watchers of `id`, or all of them; forget those nobody listens to any more.
fn notify(watchers: &Mutex<HashMap<JobId, watch::Sender<u64>>>, id: Option<&str>) {
    let mut w = watchers.lock().unwrap_or_else(|p| p.into_inner());
    match id {
        Some(id) => {
            if let Some(tx) = w.get(id) {
                tx.send_modify(|v| *v += 1);
            }
        }
        None => {
            w.retain(|_, tx| tx.receiver_count() > 0);
            for tx in w.values() {
                tx.send_modify(|v| *v += 1);
            }
        }
    }
}

/// Subscribe (again, until it works), probe health, and tick the watchers, for as long as the
/// store lives.
async fn keep_watching(store: std::sync::Weak<SharedStore>, mut push: ConnectionManager) {
    let mut subscribed = false;
    loop {
        let Some(s) = store.upgrade() else { return };
        let was = s.reachable();
        let ok = s.probe().await.is_ok();
        if ok && !subscribed {
            subscribed = push.subscribe(s.key(&["changed"])).await.is_ok();
        } else if ok {
            // The push connection reconnects (and resubscribes) when it is used.
            let _: redis::RedisResult<String> = redis::cmd("PING").query_async(&mut push).await;
        }
        if ok != was {
            if ok {
                tracing::info!(store = %s.shown_url, "job store reachable");
            } else {
                tracing::warn!(store = %s.shown_url, "job store unreachable");
            }
        }
        notify(&s.watchers, None);
        drop(s);
        tokio::time::sleep(WATCH_TICK).await;
    }
}

/// A stage of a job for the scripts' progress arguments.
pub fn queued_progress() -> Progress {
    Progress::at(JobStage::Queued, 0, crate::worker::TOTAL_STEPS)
}
