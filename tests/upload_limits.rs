//! Decompression bombs against a real `gpcr serve` process: each refused with its code from its
//! header, while the server's peak RSS (`VmHWM`) stays within a bound, eight at once included.
//! The bombs are made here as an attacker makes them: a 1.7 MB PNG declaring 30000 x 30000
//! 16-bit zeros (a real zlib stream, about 1000:1), a binary_compressed PCD whose LZF inflates
//! 88:1, headers declaring billions of points. And small clouds whose registration, not their
//! parsing, once took all the memory there was.

mod common;

use common::ServeProcess as Serve;
use reqwest::multipart::{Form, Part};
use serde_json::Value;

/// The settings the bombs meet: the issue's point limit, a small parse budget.
const MAX_POINTS: &str = "300000";
const PARSE_MEMORY_MIB: &str = "64";
/// What the server's peak RSS may grow by while it refuses them all.
const PEAK_GROWTH_MIB: u64 = 100;

/// Deflate bits, least significant first; Huffman codes most significant first (RFC 1951).
#[derive(Default)]
struct Bits {
    out: Vec<u8>,
    acc: u64,
    n: u32,
}

impl Bits {
    fn put(&mut self, value: u64, count: u32) {
        self.acc |= value << self.n;
        self.n += count;
        while self.n >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }

    fn code(&mut self, code: u64, len: u32) {
        let reversed = (0..len).fold(0, |r, i| r | (((code >> i) & 1) << (len - 1 - i)));
        self.put(reversed, len);
    }

    fn finish(mut self) -> Vec<u8> {
        if self.n > 0 {
            self.out.push(self.acc as u8);
        }
        self.out
    }
}

/// A zlib stream of `n` zero bytes at deflate's best ratio: one dynamic block whose only
/// symbols are the literal 0, "258 bytes at distance 1" (1 bit + a 1-bit distance) and the end.
fn zlib_zeros(n: u64) -> Vec<u8> {
    let mut b = Bits::default();
    b.put(1, 1); // last block
    b.put(2, 2); // dynamic Huffman
    b.put(29, 5); // 286 literal/length codes (up to 285 = length 258)
    b.put(1, 5); // 2 distance codes
    b.put(14, 4); // 18 code-length codes
    // Code-length alphabet: 18 (a run of zeros) 1 bit, lengths 1 and 2 two bits each.
    for sym in [16, 17, 18, 0, 8, 7, 9, 6, 10, 5, 11, 4, 12, 3, 13, 2, 14, 1] {
        b.put(
            match sym {
                18 => 1,
                1 | 2 => 2,
                _ => 0,
            },
            3,
        );
    }
    let (run, one, two) = ((0u64, 1u32), (2u64, 2u32), (3u64, 2u32));
    let zeros = |b: &mut Bits, mut count: u64| {
        while count > 0 {
            let k = count.min(138);
            b.code(run.0, run.1);
            b.put(k - 11, 7);
            count -= k;
        }
    };
    // Literal 0: 2 bits; 1..=255 unused; 256 (end): 2 bits; 257..=284 unused; 285: 1 bit.
    b.code(two.0, two.1);
    zeros(&mut b, 255);
    b.code(two.0, two.1);
    zeros(&mut b, 28);
    b.code(one.0, one.1);
    // Distance codes 0 (distance 1) and 1: 1 bit each.
    b.code(one.0, one.1);
    b.code(one.0, one.1);
    // Literal/length codes: 285 -> 0, literal 0 -> 10, end -> 11. Distance 1 -> 0.
    let literals = (n - 1) % 258 + 1;
    for _ in 0..literals {
        b.code(0b10, 2);
    }
    for _ in 0..(n - literals) / 258 {
        b.put(0, 2);
    }
    b.code(0b11, 2);
    let mut z = vec![0x78, 0xDA];
    z.extend(b.finish());
    let adler = ((n % 65521) << 16) | 1;
    z.extend_from_slice(&(adler as u32).to_be_bytes());
    z
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &x in bytes {
        c ^= u32::from(x);
        for _ in 0..8 {
            c = if c & 1 == 1 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 };
        }
    }
    !c
}

/// A 16-bit greyscale PNG of `w` x `h` zeros, never held in memory whole.
fn zero_png(w: u32, h: u32) -> Vec<u8> {
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut chunk = |kind: &[u8], data: &[u8]| {
        png.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let start = png.len();
        png.extend_from_slice(kind);
        png.extend_from_slice(data);
        let crc = crc32(&png[start..]);
        png.extend_from_slice(&crc.to_be_bytes());
    };
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[16, 0, 0, 0, 0]); // 16-bit grey, deflate, no filter, no interlace
    chunk(b"IHDR", &ihdr);
    // Each row: a filter byte and 2 bytes a pixel.
    chunk(b"IDAT", &zlib_zeros(u64::from(h) * (1 + 2 * u64::from(w))));
    chunk(b"IEND", &[]);
    png
}

/// LZF of `n` zero bytes: one literal, then 264-byte back references of 3 bytes each.
fn lzf_zeros(n: usize) -> Vec<u8> {
    let mut out = vec![0x00, 0x00];
    let mut left = n - 1;
    while left >= 264 {
        out.extend_from_slice(&[0xE0, 255, 0]);
        left -= 264;
    }
    match left {
        0 => {}
        1 | 2 => out.extend(std::iter::once(left as u8 - 1).chain(std::iter::repeat_n(0, left))),
        3..=8 => out.extend_from_slice(&[((left - 2) << 5) as u8, 0]),
        _ => out.extend_from_slice(&[0xE0, (left - 9) as u8, 0]),
    }
    out
}

/// A binary_compressed PCD of `points` points of 2000 bytes (xyz and a 497-float pad field).
fn inflating_pcd(points: usize) -> Vec<u8> {
    let mut f = format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z pad\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 497\n\
         WIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA binary_compressed\n"
    )
    .into_bytes();
    let unpacked = points * 2000;
    let packed = lzf_zeros(unpacked);
    f.extend_from_slice(&(packed.len() as u32).to_le_bytes());
    f.extend_from_slice(&(unpacked as u32).to_le_bytes());
    f.extend(packed);
    f
}

fn ply_declaring(vertices: u64) -> Vec<u8> {
    format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {vertices}\nproperty float x\n\
         property float y\nproperty float z\nend_header\n"
    )
    .into_bytes()
}

fn npy_declaring(rows: u64) -> Vec<u8> {
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({rows}, 3), }}");
    let mut header = dict.into_bytes();
    header.resize(118, b' ');
    header.push(b'\n');
    let mut f = b"\x93NUMPY\x01\x00".to_vec();
    f.extend_from_slice(&(header.len() as u16).to_le_bytes());
    f.extend(header);
    f
}

/// A small real cloud for the other side of each pair.
fn small_ply() -> Vec<u8> {
    let mut f = ply_declaring(3);
    for v in [[0f32, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]] {
        for c in v {
            f.extend_from_slice(&c.to_le_bytes());
        }
    }
    f
}

/// Post `source` (as `name`) against a small target; the status, the error code, the body.
async fn post(http: &reqwest::Client, base: &str, name: &str, source: Vec<u8>) -> (u16, String, Value) {
    let form = Form::new()
        .part("source", Part::bytes(source).file_name(name.to_string()))
        .part("target", Part::bytes(small_ply()).file_name("t.ply"))
        .part("options", Part::text(r#"{"intrinsics": [585, 585, 320, 240]}"#));
    let resp = http.post(format!("{base}/v1/registrations")).multipart(form).send().await.unwrap();
    let status = resp.status().as_u16();
    let body: Value = resp.json().await.unwrap();
    (status, body["error"]["code"].as_str().unwrap_or("").to_string(), body)
}

#[test]
fn the_bomb_builders_make_files_the_decoders_read() {
    // Small versions of each bomb, decoded in full: the builders write real streams.
    let png = image::load_from_memory(&zero_png(300, 7)).unwrap().into_luma16();
    assert_eq!((png.width(), png.height()), (300, 7));
    assert!(png.pixels().all(|p| p.0[0] == 0));
    let opts = gpcr::cloud::io::ReadOptions::default();
    let (c, _) = gpcr::cloud::io::parse_cloud("p.pcd", &inflating_pcd(3), &opts).unwrap();
    assert_eq!(c.points, vec![[0.0; 3]; 3]);
    let e = gpcr::cloud::io::parse_cloud("a.npy", &npy_declaring(5), &opts).unwrap_err();
    assert!(e.message.contains("0 of 5 rows"), "{}", e.message);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn decompression_bombs_are_refused_from_their_headers_with_bounded_memory() {
    let png = zero_png(30000, 30000);
    assert!(png.len() < 2 << 20, "a 1.8 MB bomb: {} bytes", png.len());
    // 90000 points of 2000 bytes: 180 MB inflated from 2 MB of LZF.
    let pcd = inflating_pcd(90_000);
    let srv = Serve::start(&[
        ("GPCR_LIMITS__MAX_POINTS", MAX_POINTS),
        ("GPCR_LIMITS__PARSE_MEMORY_MIB", PARSE_MEMORY_MIB),
    ]);
    let http = reqwest::Client::new();
    // Idle, after one request has warmed the server's buffers.
    let (s, _, body) = post(&http, &srv.base, "small.ply", small_ply()).await;
    assert!(s == 202 || s == 200, "a real pair is taken: {s} {body}");
    let idle = srv.peak_rss_mib();

    let (s, code, body) = post(&http, &srv.base, "bomb.png", png.clone()).await;
    assert_eq!((s, code.as_str()), (413, "payload_too_large"), "{body}");
    let d = &body["error"]["details"];
    assert_eq!(
        (&d["part"], &d["width"], &d["pixels"]),
        (&"source".into(), &30000.into(), &900_000_000u64.into())
    );
    let msg = body["error"]["message"].as_str().unwrap();
    assert!(msg.contains("bomb.png") && msg.contains("30000 x 30000"), "{msg}");

    let (s, code, body) = post(&http, &srv.base, "bomb.pcd", pcd.clone()).await;
    assert_eq!((s, code.as_str()), (413, "payload_too_large"), "{body}");
    assert_eq!(body["error"]["details"]["limit_mib"], 64, "{body}");
    assert!(body["error"]["details"]["needed_mib"].as_u64().unwrap() > 170, "{body}");

    let (s, code, body) = post(&http, &srv.base, "bomb.ply", ply_declaring(4_000_000_000)).await;
    assert_eq!((s, code.as_str()), (413, "payload_too_large"), "{body}");
    assert_eq!(body["error"]["details"]["points"], 4_000_000_000u64, "{body}");
    // A count within the limit that the body cannot hold: nothing reserved for it, and the
    // parser names the truncation.
    let (s, code, body) = post(&http, &srv.base, "short.ply", ply_declaring(300_000)).await;
    assert_eq!((s, code.as_str()), (400, "invalid_point_cloud"), "{body}");

    let (s, code, body) = post(&http, &srv.base, "bomb.npy", npy_declaring(9_000_000_000_000)).await;
    assert_eq!((s, code.as_str()), (413, "payload_too_large"), "{body}");

    // Eight of each at once.
    let mut tasks = Vec::new();
    for k in 0..16 {
        let (http, base) = (http.clone(), srv.base.clone());
        let (name, bytes) = if k % 2 == 0 { ("bomb.png", png.clone()) } else { ("bomb.pcd", pcd.clone()) };
        tasks.push(tokio::spawn(async move { post(&http, &base, name, bytes).await }));
    }
    for t in tasks {
        let (s, code, body) = t.await.unwrap();
        assert_eq!((s, code.as_str()), (413, "payload_too_large"), "{body}");
    }
    let peak = srv.peak_rss_mib();
    eprintln!("gpcr serve peak RSS: {idle} MiB idle, {peak} MiB after the bombs");
    assert!(peak <= idle + PEAK_GROWTH_MIB, "peak RSS {peak} MiB, idle {idle} MiB");
    // The server lives on and still takes real work.
    let (s, _, body) = post(&http, &srv.base, "small.ply", small_ply()).await;
    assert!(s == 202 || s == 200, "{s} {body}");
}

/// An XYZ file of `points`.
fn xyz(points: impl Iterator<Item = [f32; 3]>) -> Vec<u8> {
    points.map(|p| format!("{} {} {}\n", p[0], p[1], p[2])).collect::<String>().into_bytes()
}

/// Post a pair with the server's defaults and wait for its job to end: the finished view.
async fn register(http: &reqwest::Client, base: &str, source: Vec<u8>, target: Vec<u8>) -> Value {
    let form = Form::new()
        .part("source", Part::bytes(source).file_name("s.xyz"))
        .part("target", Part::bytes(target).file_name("t.xyz"));
    let resp = http.post(format!("{base}/v1/registrations")).multipart(form).send().await.unwrap();
    let job: Value = resp.json().await.unwrap();
    let id = job["id"].as_str().unwrap_or_else(|| panic!("a job: {job}")).to_string();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        let view: Value =
            http.get(format!("{base}/v1/registrations/{id}")).send().await.unwrap().json().await.unwrap();
        if ["succeeded", "failed", "canceled"].contains(&view["status"].as_str().unwrap_or("")) {
            return view;
        }
        assert!(std::time::Instant::now() < deadline, "job {id} still {} after 60 s", view["status"]);
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clouds_far_larger_than_their_voxel_register_in_bounded_memory() {
    // Each a few kB; before the free-space search counted its rays first, each took the
    // server past 24 GiB (500 copies of a point get a 2.5e-10 voxel: 7e9 samples a ray; a frame
    // 1e9 m from its sensor at 5 cm: 3e10).
    let same = xyz(std::iter::repeat_n([1.0; 3], 500));
    let far = xyz((0..40).flat_map(|i| (0..40).map(move |j| [i as f32 * 100.0, j as f32 * 100.0, 1e9])));
    let srv = Serve::start(&[]);
    let http = reqwest::Client::new();
    let idle = srv.peak_rss_mib();
    for (name, cloud) in [("500 copies of one point", &same), ("a frame 1e9 m away", &far)] {
        let view = register(&http, &srv.base, cloud.clone(), cloud.clone()).await;
        assert_eq!(view["status"], "succeeded", "{name}: {view}");
        assert_eq!(view["result"]["success"], false, "{name}: nothing to trust: {}", view["result"]);
        let peak = srv.peak_rss_mib();
        assert!(peak <= idle + PEAK_GROWTH_MIB, "{name}: peak RSS {peak} MiB, idle {idle} MiB");
    }
    // The server lives on and still takes real work.
    let (s, _, body) = post(&http, &srv.base, "small.ply", small_ply()).await;
    assert!(s == 202 || s == 200, "{s} {body}");
}
