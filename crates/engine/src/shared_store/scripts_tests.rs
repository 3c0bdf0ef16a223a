//! Each state change of the store, one script at a time, against a real `redis-server` (one per
//! test, on a free port, no persistence): what the keys hold after it, read with plain
//! commands.

use super::*;
use redis::Commands;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A redis-server of the test's own, stopped on drop.
struct Redis {
    child: Child,
    conn: redis::Connection,
    scripts: Scripts,
}

impl Drop for Redis {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

const P: &str = "t";
const PROGRESS_JSON: &str = r#"{"stage":"queued","step":0,"total":1,"percent":0}"#;
const LOST: &str = r#"{"code":"worker_lost","message":"lost after %d attempts"}"#;
const CANCELED: &str = r#"{"code":"canceled","message":"canceled"}"#;

/// A server, or `None` (said loudly) where redis-server is not installed and CI does not
/// require it (`GPCR_REQUIRE_TEST_DATA=1`, as `.ci/run` sets, makes it a failure).
fn redis() -> Option<Redis> {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let spawned = Command::new("redis-server")
        .args(["--port", &port.to_string(), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn();
    let Ok(child) = spawned else {
        let required = std::env::var("GPCR_REQUIRE_TEST_DATA").is_ok_and(|v| v == "1");
        assert!(!required, "redis-server is not installed (.ci/run installs it)");
        use std::io::Write;
        let _ = writeln!(std::io::stderr(), "SKIPPED store script test: redis-server is not installed");
        return None;
    };
    let client = redis::Client::open(format!("redis://127.0.0.1:{port}/0")).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Ok(conn) = client.get_connection() {
            return Some(Redis { child, conn, scripts: Scripts::new() });
        }
        assert!(Instant::now() < deadline, "redis-server did not answer within 10 s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

impl Redis {
    fn run<T: redis::FromRedisValue>(&mut self, op: Op, args: &[&str]) -> T {
        let mut inv = self.scripts.get(op).prepare_invoke();
        inv.arg(P);
        for a in args {
            inv.arg(*a);
        }
        inv.invoke(&mut self.conn).unwrap()
    }

    fn submit(&mut self, capacity: usize, ids: &[&str]) -> (u8, usize) {
        let (cap, n) = (capacity.to_string(), ids.len().to_string());
        let mut args = vec![cap.as_str(), n.as_str(), "", "60", PROGRESS_JSON];
        for id in ids {
            args.extend([*id, "", "{}", "input-bytes"]);
        }
        self.run(Op::Submit, &args)
    }

    fn claim(&mut self, worker: &str, visibility_ms: u64) -> Vec<String> {
        let vis = visibility_ms.to_string();
        self.run(Op::Claim, &[worker, "1", "0", &vis])
    }

    fn reap(&mut self, max_attempts: u32) -> usize {
        let max = max_attempts.to_string();
        self.run(Op::Reap, &[&max, "60", "600", LOST, CANCELED, PROGRESS_JSON])
    }

    fn field(&mut self, id: &str, name: &str) -> Option<String> {
        self.conn.hget(format!("{P}:job:{id}"), name).unwrap()
    }

    fn queued(&mut self) -> Vec<String> {
        self.conn.zrange(format!("{P}:queued"), 0, -1).unwrap()
    }

    fn inflight(&mut self) -> Vec<(String, f64)> {
        self.conn.zrange_withscores(format!("{P}:inflight"), 0, -1).unwrap()
    }
}

#[test]
fn submit_over_capacity_queues_nothing() {
    let Some(mut r) = redis() else { return };
    assert_eq!(r.submit(2, &["a", "b", "c"]), (0, 0), "three do not fit in two");
    assert!(r.queued().is_empty());
    assert_eq!(r.field("a", "status"), None, "no job hash was written");
    assert_eq!(r.submit(2, &["a", "b"]), (1, 2));
    assert_eq!(r.queued(), ["a", "b"]);
    assert_eq!(
        (r.field("a", "status").as_deref(), r.field("a", "attempts").as_deref()),
        (Some("queued"), Some("0"))
    );
    assert_eq!(r.field("b", "input").as_deref(), Some("input-bytes"));
    assert_eq!(r.submit(2, &["c"]), (0, 2), "full: the depth is reported, c not queued");
    assert_eq!(r.queued(), ["a", "b"]);
}

#[test]
fn claim_takes_the_oldest_and_holds_it_until_its_deadline() {
    let Some(mut r) = redis() else { return };
    assert_eq!(r.claim("w1", 5000), ["empty"]);
    r.submit(10, &["a", "b"]);
    assert_eq!(r.claim("w1", 5000), ["jobs", "a"]);
    assert_eq!(r.field("a", "status").as_deref(), Some("running"));
    assert_eq!(
        (r.field("a", "worker").as_deref(), r.field("a", "attempts").as_deref()),
        (Some("w1"), Some("1"))
    );
    assert!(r.field("a", "started").is_some());
    assert_eq!(r.queued(), ["b"]);
    let inflight = r.inflight();
    assert_eq!(inflight.len(), 1);
    let now: (u64, u64) = redis::cmd("TIME").query(&mut r.conn).unwrap();
    let now_ms = (now.0 * 1000 + now.1 / 1000) as f64;
    assert!((inflight[0].1 - (now_ms + 5000.0)).abs() < 1000.0, "deadline {} vs now {now_ms}", inflight[0].1);
}

#[test]
fn heartbeat_renews_only_its_holders_claim() {
    let Some(mut r) = redis() else { return };
    r.submit(10, &["a"]);
    r.claim("w1", 1000);
    let before = r.inflight()[0].1;
    std::thread::sleep(Duration::from_millis(20));
    let answers: Vec<String> = r.run(Op::Heartbeat, &["w1", "60000", "a"]);
    assert_eq!(answers, ["ok"]);
    assert!(r.inflight()[0].1 > before + 50_000.0, "the deadline moved a minute on");
    let answers: Vec<String> = r.run(Op::Heartbeat, &["w2", "60000", "a"]);
    assert_eq!(answers, ["lost"], "another worker's heartbeat does not hold it");
    let _: () = r.conn.hset(format!("{P}:job:a"), "cancel", "1").unwrap();
    let answers: Vec<String> = r.run(Op::Heartbeat, &["w1", "60000", "a"]);
    assert_eq!(answers, ["cancel"]);
    let ended: u8 = r.run(Op::Finish, &["w1", "a", "canceled", "60", "600", CANCELED, "", "0.5"]);
    assert_eq!(ended, 1);
    let answers: Vec<String> = r.run(Op::Heartbeat, &["w1", "60000", "a"]);
    assert_eq!(answers, ["done"]);
}

#[test]
fn reap_requeues_a_lapsed_claim_in_its_place_then_fails_it_at_max_attempts() {
    let Some(mut r) = redis() else { return };
    r.submit(10, &["a", "b"]);
    r.claim("w1", 1);
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(r.reap(2), 1);
    assert_eq!(r.queued(), ["a", "b"], "back in its old place, before b");
    assert_eq!((r.field("a", "status").as_deref(), r.field("a", "worker")), (Some("queued"), None));
    assert!(r.inflight().is_empty());
    assert_eq!(r.claim("w2", 1), ["jobs", "a"]);
    assert_eq!(r.field("a", "attempts").as_deref(), Some("2"));
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(r.reap(2), 1);
    assert_eq!(r.field("a", "status").as_deref(), Some("failed"));
    let err: serde_json::Value = serde_json::from_str(&r.field("a", "error").unwrap()).unwrap();
    assert_eq!(
        (err["code"].as_str(), err["message"].as_str()),
        (Some("worker_lost"), Some("lost after 2 attempts"))
    );
    let ttl: i64 = r.conn.ttl(format!("{P}:job:a")).unwrap();
    assert!(ttl > 0 && ttl <= 60, "a finished job expires: {ttl}");
    let tomb: bool = r.conn.exists(format!("{P}:gone:a")).unwrap();
    assert!(tomb, "and leaves a tombstone for 410");
    assert_eq!(r.queued(), ["b"]);
}

#[test]
fn hand_back_requeues_without_counting_the_attempt() {
    let Some(mut r) = redis() else { return };
    r.submit(10, &["a"]);
    r.claim("w1", 60000);
    let n: usize = r.run(Op::HandBack, &["w2", PROGRESS_JSON, "a"]);
    assert_eq!(n, 0, "not w2's to give back");
    assert_eq!(r.field("a", "status").as_deref(), Some("running"));
    let n: usize = r.run(Op::HandBack, &["w1", PROGRESS_JSON, "a"]);
    assert_eq!(n, 1);
    assert_eq!(
        (r.field("a", "status").as_deref(), r.field("a", "attempts").as_deref()),
        (Some("queued"), Some("0"))
    );
    assert_eq!(r.queued(), ["a"]);
    assert!(r.inflight().is_empty());
}

#[test]
fn cancel_ends_a_waiting_job_and_flags_a_claimed_one_until_reaped() {
    let Some(mut r) = redis() else { return };
    r.submit(10, &["a", "b"]);
    r.claim("w1", 1);
    let st: String = r.run(Op::Cancel, &["b", "60", "600", CANCELED]);
    assert_eq!(st, "canceled", "a waiting job ends at once");
    assert_eq!(r.field("b", "status").as_deref(), Some("canceled"));
    assert!(r.queued().is_empty());
    let st: String = r.run(Op::Cancel, &["a", "60", "600", CANCELED]);
    assert_eq!(st, "running", "a claimed job is flagged; its worker stops");
    assert_eq!(r.field("a", "cancel").as_deref(), Some("1"));
    // Its worker is gone: the reaper ends it canceled, not queued again.
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(r.reap(3), 1);
    assert_eq!(r.field("a", "status").as_deref(), Some("canceled"));
    let st: String = r.run(Op::Cancel, &["a", "60", "600", CANCELED]);
    assert_eq!(st, "canceled", "an ended job answers its status");
    let st: String = r.run(Op::Cancel, &["nobody", "60", "600", CANCELED]);
    assert_eq!(st, "unknown");
    let _: () = r.conn.del(format!("{P}:job:b")).unwrap();
    let st: String = r.run(Op::Cancel, &["b", "60", "600", CANCELED]);
    assert_eq!(st, "gone", "an evicted job is gone (410), not unknown");
}

#[test]
fn a_result_from_a_worker_that_lost_the_job_is_dropped() {
    let Some(mut r) = redis() else { return };
    r.submit(10, &["a"]);
    r.claim("w1", 1);
    std::thread::sleep(Duration::from_millis(20));
    r.reap(5);
    r.claim("w2", 60000);
    let out = r#"{"transform":"w1's"}"#;
    let ended: u8 = r.run(Op::Finish, &["w1", "a", "succeeded", "60", "600", "", out, "1.0"]);
    assert_eq!(ended, 0, "w1 no longer holds it");
    assert_eq!((r.field("a", "status").as_deref(), r.field("a", "output")), (Some("running"), None));
    let moved: u8 = r.run(Op::Progress, &["w1", "a", PROGRESS_JSON]);
    assert_eq!(moved, 0, "nor may it move the progress");
    let out = r#"{"transform":"w2's"}"#;
    let ended: u8 =
        r.run(Op::Finish, &["w2", "a", "succeeded", "60", "600", "", out, "2.0", "preview", "png-bytes"]);
    assert_eq!(ended, 1);
    assert_eq!(r.field("a", "status").as_deref(), Some("succeeded"));
    assert_eq!(r.field("a", "output").as_deref(), Some(out));
    assert_eq!(r.field("a", "img:preview").as_deref(), Some("png-bytes"));
    let avg: String = r.conn.hget(format!("{P}:stats"), "job_seconds").unwrap();
    assert_eq!(avg.parse::<f64>().unwrap(), 2.0, "the first job sets the moving average");
    assert!(r.inflight().is_empty());
}
