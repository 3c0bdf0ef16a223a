//! The server in this test process on an ephemeral loopback port, stopped gracefully.

use gpcr::config::{FlagOverrides, Settings};
use std::time::Duration;

pub struct TestServer {
    pub base: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    handle: tokio::task::JoinHandle<()>,
}

impl TestServer {
    /// Settings from the embedded defaults and `env` (`GPCR_*` pairs).
    pub async fn start(env: &[(&str, &str)]) -> TestServer {
        TestServer::start_with_runner(env, gpcr::engine::run_plan).await
    }

    /// The same with another job runner (one that panics on some jobs).
    pub async fn start_with_runner(env: &[(&str, &str)], runner: gpcr::engine::Runner) -> TestServer {
        let env: Vec<(String, String)> = env.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        let settings = Settings::load(None, env, &FlagOverrides::default()).unwrap();
        let state = gpcr::server::build_state_with_runner(settings, runner).expect("server state");
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let handle = tokio::spawn(async move {
            let stop = async {
                let _ = rx.await;
            };
            gpcr::server::serve_with(listener, state, stop, Duration::from_secs(5)).await.unwrap();
        });
        TestServer { base, stop: Some(tx), handle }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub async fn stop(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        let joined = tokio::time::timeout(Duration::from_secs(20), self.handle)
            .await
            .expect("the server stops within 20 s of its shutdown signal");
        // The task unwraps `serve_with`'s result: a serve error is a panic here.
        joined.expect("the server ends without an error");
    }
}
