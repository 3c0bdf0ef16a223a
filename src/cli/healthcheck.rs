//! `gpcr healthcheck`: a dependency-free HTTP/1.1 GET of /healthz, so container images need no
//! curl. Plain TCP on purpose: the health endpoint is local and unauthenticated.

use gpcr::error::{Error, ErrorCode, Result};
use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

pub fn run(url: &str) -> Result<i32> {
    let rest = url
        .strip_prefix("http://")
        .ok_or_else(|| Error::invalid_argument("url", url, "only http:// URLs"))?;
    let (host, path) = rest.split_once('/').map_or((rest, "/".to_string()), |(h, p)| (h, format!("/{p}")));
    let addr = host
        .to_socket_addrs()
        .ok()
        .and_then(|mut a| a.next())
        .ok_or_else(|| Error::invalid_argument("url", url, "cannot resolve the host"))?;
    let unhealthy = |why: String| Error::new(ErrorCode::Io, format!("unhealthy: {why}"));
    let mut s =
        TcpStream::connect_timeout(&addr, Duration::from_secs(3)).map_err(|e| unhealthy(e.to_string()))?;
    let _ = s.set_read_timeout(Some(Duration::from_secs(3)));
    write!(s, "GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n")
        .map_err(|e| unhealthy(e.to_string()))?;
    let mut head = [0u8; 64];
    let n = s.read(&mut head).map_err(|e| unhealthy(e.to_string()))?;
    let line = String::from_utf8_lossy(&head[..n]);
    if line.starts_with("HTTP/1.1 200") || line.starts_with("HTTP/1.0 200") {
        println!("healthy");
        Ok(0)
    } else {
        Err(unhealthy(line.lines().next().unwrap_or("no answer").to_string()))
    }
}
