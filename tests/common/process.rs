//! One `gpcr serve` process on a free port: what a user runs, signals and memory included.

use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// One `gpcr serve` process on a free port.
pub struct ServeProcess {
    pub base: String,
    pub child: Child,
}

impl ServeProcess {
    pub fn start(env: &[(&str, &str)]) -> ServeProcess {
        ServeProcess::start_on(super::free_port(), env)
    }

    /// On a given port (a restart where clients expect the server).
    pub fn start_on(port: u16, env: &[(&str, &str)]) -> ServeProcess {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_gpcr"));
        cmd.args(["serve", "--bind", &format!("127.0.0.1:{port}")])
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let child = cmd.spawn().expect("gpcr serve starts");
        let s = ServeProcess { base: format!("http://127.0.0.1:{port}"), child };
        let deadline = Instant::now() + Duration::from_secs(30);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(Instant::now() < deadline, "gpcr serve did not listen within 30 s");
            std::thread::sleep(Duration::from_millis(20));
        }
        s
    }

    /// The process's peak resident memory so far, MiB (Linux `VmHWM`).
    pub fn peak_rss_mib(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        let line = status.lines().find(|l| l.starts_with("VmHWM:")).expect("VmHWM in /proc status");
        let kb: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
        kb / 1024
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// The port it listens on.
    pub fn port(&self) -> u16 {
        self.base.rsplit(':').next().and_then(|p| p.parse().ok()).expect("base ends with the port")
    }

    /// Send SIGTERM, as an orchestrator stopping the server does.
    pub fn terminate(&self) {
        let ok = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().unwrap();
        assert!(ok.success(), "kill -TERM");
    }

    /// Wait for the process to exit, at most `limit`; `None` if it is still running then.
    pub fn wait_exit(&mut self, limit: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + limit;
        while Instant::now() < deadline {
            if let Some(status) = self.child.try_wait().unwrap() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
