//! The store's state changes, each one Lua script so that Redis runs it atomically: no two
//! replicas ever see a half-made change (a job queued but not stored, claimed twice, finished
//! by a worker that no longer holds it). Times are Redis's own clock (`TIME`), so replicas with
//! skewed clocks still agree on deadlines.
//!
//! Keys, under the deployment's prefix `P` (`store.key_prefix`):
//! - `P:job:{id}`   hash: status, progress (JSON), created/started/finished (ms), attempts,
//!   worker, cancel, key (the lockstep batch key), seq, summary (JSON), input (the request's
//!   bytes), output (JSON), error (JSON), `img:{name}` (PNG). No expiry until the job ends, then
//!   `results.ttl_s`.
//! - `P:queued`     sorted set of waiting job ids by submission order.
//! - `P:inflight`   sorted set of claimed job ids by the deadline of their visibility timeout.
//! - `P:gone:{id}`  a finished job's tombstone, outliving it so its id answers 410, not 404.
//! - `P:batch:{id}` list of a batch's job ids.
//! - `P:wake`       list a worker blocks on while the queue is empty.
//! - `P:stats`      hash: the moving average of seconds per job.
//! - `P:workers`    hash: each live worker's capabilities (JSON) for the api replicas.
//! - channel `P:changed` carries the id of every job that changed.

/// Shared helpers, prepended to every script: `now()` in ms, and `finish(...)` which ends a job
/// (terminal status, expiry, tombstone, notification).
const PRELUDE: &str = r#"
local p = ARGV[1]
local function now()
  local t = redis.call('TIME')
  return tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
end
local function stage_of(job, stage)
  local raw = redis.call('HGET', job, 'progress')
  local pr = raw and cjson.decode(raw) or {step = 0, total = 1, percent = 0}
  pr.stage = stage
  return cjson.encode(pr)
end
local function finish(id, status, err, ttl, tomb_ttl)
  local job = p .. ':job:' .. id
  redis.call('HSET', job, 'status', status, 'finished', now(), 'progress', stage_of(job, status))
  if err and err ~= '' then redis.call('HSET', job, 'error', err) end
  redis.call('ZREM', p .. ':inflight', id)
  redis.call('ZREM', p .. ':queued', id)
  redis.call('EXPIRE', job, ttl)
  redis.call('SET', p .. ':gone:' .. id, '1', 'EX', tomb_ttl)
  redis.call('PUBLISH', p .. ':changed', id)
end
local function terminal(status)
  return status == 'succeeded' or status == 'failed' or status == 'canceled'
end
"#;

/// ARGV: prefix, capacity, n, batch id (or ""), batch ttl s, queued progress JSON, then per
/// job: id, batch key, summary JSON, input bytes. All or nothing: `{0, depth}` when the jobs do
/// not fit, `{1, depth}` once queued.
const SUBMIT: &str = r#"
local cap, n, batch = tonumber(ARGV[2]), tonumber(ARGV[3]), ARGV[4]
local depth = redis.call('ZCARD', p .. ':queued')
if depth + n > cap then return {0, depth} end
local t = now()
for i = 0, n - 1 do
  local base = 7 + i * 4
  local id = ARGV[base]
  local seq = redis.call('INCR', p .. ':seq')
  redis.call('HSET', p .. ':job:' .. id, 'status', 'queued', 'created', t, 'queued_at', t,
    'attempts', 0, 'key', ARGV[base + 1], 'seq', seq, 'summary', ARGV[base + 2],
    'input', ARGV[base + 3], 'batch', batch, 'progress', ARGV[6])
  redis.call('ZADD', p .. ':queued', seq, id)
  if batch ~= '' then redis.call('RPUSH', p .. ':batch:' .. batch, id) end
  redis.call('LPUSH', p .. ':wake', id)
end
if batch ~= '' then redis.call('EXPIRE', p .. ':batch:' .. batch, tonumber(ARGV[5])) end
redis.call('LTRIM', p .. ':wake', 0, 999)
return {1, depth + n}
"#;

/// ARGV: prefix, worker, max pairs, batch window ms, visibility ms. The oldest waiting job and,
/// when it generates, up to max-1 later jobs of its batch key; while the batch is short and the
/// oldest has waited less than the window: `{'wait', ms}`. `{'empty'}` when nothing waits.
const CLAIM: &str = r#"
local w, max, window, vis = ARGV[2], tonumber(ARGV[3]), tonumber(ARGV[4]), tonumber(ARGV[5])
local t = now()
local head
while true do
  local h = redis.call('ZRANGE', p .. ':queued', 0, 0)
  if #h == 0 then return {'empty'} end
  head = h[1]
  local st = redis.call('HGET', p .. ':job:' .. head, 'status')
  if st == 'queued' then break end
  redis.call('ZREM', p .. ':queued', head) -- expired or no longer waiting
end
local key = redis.call('HGET', p .. ':job:' .. head, 'key')
local take = {head}
if key and key ~= '' and max > 1 then
  for _, id in ipairs(redis.call('ZRANGE', p .. ':queued', 1, 500)) do
    if #take >= max then break end
    if redis.call('HGET', p .. ':job:' .. id, 'key') == key then table.insert(take, id) end
  end
  local since = tonumber(redis.call('HGET', p .. ':job:' .. head, 'queued_at') or t)
  if #take < max and t - since < window then return {'wait', tostring(window - (t - since))} end
end
local out = {'jobs'}
for _, id in ipairs(take) do
  local job = p .. ':job:' .. id
  redis.call('ZREM', p .. ':queued', id)
  redis.call('ZADD', p .. ':inflight', t + vis, id)
  redis.call('HINCRBY', job, 'attempts', 1)
  redis.call('HSET', job, 'status', 'running', 'worker', w)
  if not redis.call('HGET', job, 'started') then redis.call('HSET', job, 'started', t) end
  redis.call('PUBLISH', p .. ':changed', id)
  table.insert(out, id)
end
return out
"#;

/// ARGV: prefix, worker, visibility ms, ids... Extends the deadline of each job this worker
/// still holds; answers per id 'ok', 'cancel' (asked to stop), 'done' (ended: its result is in)
/// or 'lost' (no longer its job).
const HEARTBEAT: &str = r#"
local w, vis = ARGV[2], tonumber(ARGV[3])
local t = now()
local res = {}
for i = 4, #ARGV do
  local id = ARGV[i]
  local job = p .. ':job:' .. id
  local st = redis.call('HGET', job, 'status')
  if terminal(st) then
    table.insert(res, 'done')
  elseif redis.call('HGET', job, 'worker') ~= w or st ~= 'running' then
    table.insert(res, 'lost')
  else
    redis.call('ZADD', p .. ':inflight', 'XX', t + vis, id)
    table.insert(res, redis.call('HGET', job, 'cancel') == '1' and 'cancel' or 'ok')
  end
end
return res
"#;

/// ARGV: prefix, max attempts, ttl s, tombstone ttl s, worker_lost error JSON (with `%d` for
/// the attempts), canceled error JSON, queued progress JSON. Jobs past their deadline go back
/// to the queue in their old place, or fail as worker_lost after max attempts, or end canceled
/// when a cancel was asked while their worker was gone. Returns how many were handled.
const REAP: &str = r#"
local max, ttl, tomb = tonumber(ARGV[2]), tonumber(ARGV[3]), tonumber(ARGV[4])
local due = redis.call('ZRANGEBYSCORE', p .. ':inflight', '-inf', now(), 'LIMIT', 0, 100)
for _, id in ipairs(due) do
  redis.call('ZREM', p .. ':inflight', id)
  local job = p .. ':job:' .. id
  if redis.call('HGET', job, 'status') == 'running' then
    local attempts = tonumber(redis.call('HGET', job, 'attempts') or '0')
    if redis.call('HGET', job, 'cancel') == '1' then
      finish(id, 'canceled', ARGV[6], ttl, tomb)
    elseif attempts >= max then
      finish(id, 'failed', string.format(ARGV[5], attempts), ttl, tomb)
    else
      redis.call('HSET', job, 'status', 'queued', 'queued_at', now(), 'progress', ARGV[7])
      redis.call('HDEL', job, 'worker')
      redis.call('ZADD', p .. ':queued', tonumber(redis.call('HGET', job, 'seq')), id)
      redis.call('LPUSH', p .. ':wake', id)
      redis.call('PUBLISH', p .. ':changed', id)
    end
  end
end
return #due
"#;

/// ARGV: prefix, worker, id, progress JSON. Only the holder of a running job moves it.
const PROGRESS: &str = r#"
local job = p .. ':job:' .. ARGV[3]
if redis.call('HGET', job, 'worker') ~= ARGV[2] or redis.call('HGET', job, 'status') ~= 'running' then
  return 0
end
redis.call('HSET', job, 'progress', ARGV[4])
redis.call('PUBLISH', p .. ':changed', ARGV[3])
return 1
"#;

/// ARGV: prefix, worker, id, status, ttl s, tombstone ttl s, error JSON or "", output JSON or
/// "", seconds the job took, then image name/bytes pairs. Ends a job this worker holds (0 when
/// it no longer does: the result of a job taken over or canceled meanwhile is dropped).
const FINISH: &str = r#"
local w, id = ARGV[2], ARGV[3]
local job = p .. ':job:' .. id
if redis.call('HGET', job, 'worker') ~= w or redis.call('HGET', job, 'status') ~= 'running' then
  return 0
end
if ARGV[8] ~= '' then redis.call('HSET', job, 'output', ARGV[8]) end
for i = 10, #ARGV, 2 do redis.call('HSET', job, 'img:' .. ARGV[i], ARGV[i + 1]) end
finish(id, ARGV[4], ARGV[7], tonumber(ARGV[5]), tonumber(ARGV[6]))
local secs = tonumber(ARGV[9])
local avg = tonumber(redis.call('HGET', p .. ':stats', 'job_seconds') or secs)
redis.call('HSET', p .. ':stats', 'job_seconds', tostring(0.9 * avg + 0.1 * secs))
return 1
"#;

/// ARGV: prefix, worker, queued progress JSON, ids... A stopping worker gives back the jobs it
/// holds: queued again in their place, the attempt not counted. Returns how many.
const HAND_BACK: &str = r#"
local n = 0
for i = 4, #ARGV do
  local id = ARGV[i]
  local job = p .. ':job:' .. id
  if redis.call('HGET', job, 'worker') == ARGV[2] and redis.call('HGET', job, 'status') == 'running' then
    redis.call('HSET', job, 'status', 'queued', 'queued_at', now(), 'progress', ARGV[3])
    redis.call('HDEL', job, 'worker')
    redis.call('HINCRBY', job, 'attempts', -1)
    redis.call('ZREM', p .. ':inflight', id)
    redis.call('ZADD', p .. ':queued', tonumber(redis.call('HGET', job, 'seq')), id)
    redis.call('LPUSH', p .. ':wake', id)
    redis.call('PUBLISH', p .. ':changed', id)
    n = n + 1
  end
end
return n
"#;

/// ARGV: prefix, id, ttl s, tombstone ttl s, canceled error JSON. A waiting job ends canceled at
/// once; a running one is flagged (its worker stops at its next heartbeat). Answers the status
/// after the call, or 'gone' (expired) / 'unknown'.
const CANCEL: &str = r#"
local id = ARGV[2]
local job = p .. ':job:' .. id
local st = redis.call('HGET', job, 'status')
if not st then
  return redis.call('EXISTS', p .. ':gone:' .. id) == 1 and 'gone' or 'unknown'
end
if terminal(st) then return st end
redis.call('HSET', job, 'cancel', '1')
if st == 'queued' then
  finish(id, 'canceled', ARGV[5], tonumber(ARGV[3]), tonumber(ARGV[4]))
  return 'canceled'
end
redis.call('PUBLISH', p .. ':changed', id)
return st
"#;

/// One script of the store.
#[derive(Debug, Clone, Copy)]
pub enum Op {
    Submit,
    Claim,
    Heartbeat,
    Reap,
    Progress,
    Finish,
    HandBack,
    Cancel,
}

/// The scripts, compiled once (redis-rs sends EVALSHA and loads a script Redis lost).
pub struct Scripts {
    scripts: Vec<redis::Script>,
}

impl Scripts {
    pub fn new() -> Scripts {
        let bodies = [SUBMIT, CLAIM, HEARTBEAT, REAP, PROGRESS, FINISH, HAND_BACK, CANCEL];
        Scripts { scripts: bodies.iter().map(|b| redis::Script::new(&format!("{PRELUDE}{b}"))).collect() }
    }

    pub fn get(&self, op: Op) -> &redis::Script {
        &self.scripts[op as usize]
    }
}

#[cfg(test)]
#[path = "scripts_tests.rs"]
mod tests;
