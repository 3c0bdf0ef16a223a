//! PCD (Point Cloud Library) reader: DATA ascii, binary and binary_compressed (LZF).
//!
//! VIEWPOINT (tx ty tz qw qx qy qz) is the sensor's pose in the points' frame; the points are
//! not moved by it (PCL does not either). A translation other than zero becomes the cloud's
//! stated sensor position (`PointCloud::viewpoint`): the free-space checks look from there.

use super::common::{
    ExpectedFound, Scalar, as_text, at_column, at_line, at_offset, check_declared, column_of, numbered_lines,
    safe_capacity, shown,
};
use crate::cloud::PointCloud;
use crate::error::Result;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Data {
    Ascii,
    Binary,
    Compressed,
}

#[derive(Debug)]
struct Field {
    name: String,
    ty: Scalar,
    count: usize,
    /// Byte offset within a binary record.
    offset: usize,
}

/// How a field's first value turns into the cloud: a coordinate, a normal or packed colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Axis(usize),
    Normal(usize),
    Rgb,
    Other,
}

struct Header {
    fields: Vec<Field>,
    points: u64,
    /// The VIEWPOINT translation, when not the origin.
    viewpoint: Option<[f32; 3]>,
    data: Data,
    body: usize,
    body_line: usize,
}

fn pcd_type(ty: &str, size: usize) -> Option<Scalar> {
    Some(match (ty, size) {
        ("I", 1) => Scalar::I8,
        ("I", 2) => Scalar::I16,
        ("I", 4) => Scalar::I32,
        ("I", 8) => Scalar::I64,
        ("U", 1) => Scalar::U8,
        ("U", 2) => Scalar::U16,
        ("U", 4) => Scalar::U32,
        ("U", 8) => Scalar::U64,
        ("F", 4) => Scalar::F32,
        ("F", 8) => Scalar::F64,
        _ => return None,
    })
}

fn parse_header(file: &str, bytes: &[u8]) -> Result<Header> {
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let (mut names, mut sizes, mut types, mut counts) = (None, None, None, None);
    let mut viewpoint = None;
    let (mut width, mut height, mut points) = (None, None, None);
    let mut list_line = 0usize;
    let data = loop {
        line_no += 1;
        let rest = bytes.get(pos..).unwrap_or_default();
        let end = rest.iter().position(|&b| b == b'\n');
        let raw = rest.get(..end.unwrap_or(rest.len())).unwrap_or_default();
        if raw.is_empty() && end.is_none() {
            return Err(at_line(file, line_no, "header has no DATA line")
                .expected_found("DATA ascii|binary|binary_compressed", "end of file"));
        }
        let line = as_text(file, raw, line_no, pos)?;
        let line = line.strip_suffix('\r').unwrap_or(line);
        pos = pos.saturating_add(raw.len() + 1).min(bytes.len());
        let mut tok = line.split_whitespace();
        let key = tok.next().unwrap_or("");
        let args: Vec<&str> = tok.collect();
        let bad = |expected: &str| {
            at_line(file, line_no, format!("expected {expected}, found {}", shown(line)))
                .expected_found(expected, line)
        };
        let number = |what: &str| -> Result<u64> {
            match args[..] {
                [a] => a.parse::<u64>().map_err(|_| bad(&format!("{what} <count>"))),
                _ => Err(bad(&format!("{what} <count>"))),
            }
        };
        match key {
            "" => {}
            k if k.starts_with('#') => {}
            "VERSION" => {}
            "VIEWPOINT" => {
                let v: Vec<f64> = args.iter().filter_map(|a| a.parse::<f64>().ok()).collect();
                if v.len() != 7 || args.len() != 7 || v.iter().any(|x| !x.is_finite()) {
                    return Err(bad("VIEWPOINT tx ty tz qw qx qy qz (7 finite numbers)"));
                }
                viewpoint = (v[..3] != [0.0; 3]).then(|| [v[0] as f32, v[1] as f32, v[2] as f32]);
            }
            "FIELDS" => {
                names = Some(args.iter().map(|s| s.to_string()).collect::<Vec<_>>());
                list_line = line_no;
            }
            "SIZE" => {
                sizes = Some(
                    args.iter()
                        .map(|s| s.parse::<usize>())
                        .collect::<std::result::Result<Vec<_>, _>>()
                        .map_err(|_| bad("SIZE <bytes>..."))?,
                )
            }
            "TYPE" => types = Some(args.iter().map(|s| s.to_string()).collect::<Vec<_>>()),
            "COUNT" => {
                counts = Some(
                    args.iter()
                        .map(|s| s.parse::<usize>())
                        .collect::<std::result::Result<Vec<_>, _>>()
                        .map_err(|_| bad("COUNT <n>..."))?,
                )
            }
            "WIDTH" => width = Some(number("WIDTH")?),
            "HEIGHT" => height = Some(number("HEIGHT")?),
            "POINTS" => points = Some(number("POINTS")?),
            "DATA" => {
                break match args.first().copied() {
                    Some("ascii") => Data::Ascii,
                    Some("binary") => Data::Binary,
                    Some("binary_compressed") => Data::Compressed,
                    _ => return Err(bad("DATA ascii|binary|binary_compressed")),
                };
            }
            _ => {
                return Err(bad(
                    "a PCD header keyword (VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS DATA)",
                ));
            }
        }
    };
    let missing = |what: &str| {
        at_line(file, line_no, format!("header has no {what} line before DATA"))
            .expected_found(format!("{what} line"), "DATA")
    };
    let names = names.ok_or_else(|| missing("FIELDS"))?;
    let sizes = sizes.ok_or_else(|| missing("SIZE"))?;
    let types = types.ok_or_else(|| missing("TYPE"))?;
    let counts = counts.unwrap_or_else(|| vec![1; names.len()]);
    for (what, n) in [("SIZE", sizes.len()), ("TYPE", types.len()), ("COUNT", counts.len())] {
        if n != names.len() {
            return Err(at_line(file, list_line, format!("{} FIELDS but {n} {what} entries", names.len()))
                .expected_found(format!("{} {what} entries", names.len()), n));
        }
    }
    let width = width.ok_or_else(|| missing("WIDTH"))?;
    let height = height.unwrap_or(1);
    let grid = width.checked_mul(height);
    let points = points.or(grid).unwrap_or(u64::MAX);
    if grid != Some(points) {
        return Err(at_line(
            file,
            line_no,
            format!("WIDTH*HEIGHT = {width}*{height} does not match POINTS {points}"),
        )
        .expected_found(format!("POINTS {}", width.saturating_mul(height)), points));
    }
    let mut fields = Vec::with_capacity(names.len());
    let mut offset = 0usize;
    for (((name, size), ty), count) in names.into_iter().zip(sizes).zip(&types).zip(counts) {
        let Some(scalar) = pcd_type(ty, size) else {
            return Err(at_line(
                file,
                list_line,
                format!("field {name:?}: unsupported TYPE {ty} with SIZE {size}"),
            )
            .expected_found(
                "TYPE I/U with SIZE 1, 2, 4 or 8, or TYPE F with SIZE 4 or 8",
                format!("{ty} {size}"),
            ));
        };
        if count == 0 {
            return Err(at_line(file, list_line, format!("field {name:?} has COUNT 0"))
                .expected_found("COUNT >= 1", 0));
        }
        let len = size.checked_mul(count).ok_or_else(|| at_line(file, list_line, "field size overflows"))?;
        fields.push(Field { name, ty: scalar, count, offset });
        offset = offset.checked_add(len).ok_or_else(|| at_line(file, list_line, "record size overflows"))?;
    }
    Ok(Header { fields, points, viewpoint, data, body: pos, body_line: line_no + 1 })
}

fn roles(file: &str, fields: &[Field], line: usize) -> Result<Vec<Role>> {
    let role = |f: &Field| match f.name.as_str() {
        "x" => Role::Axis(0),
        "y" => Role::Axis(1),
        "z" => Role::Axis(2),
        "normal_x" | "nx" => Role::Normal(0),
        "normal_y" | "ny" => Role::Normal(1),
        "normal_z" | "nz" => Role::Normal(2),
        "rgb" | "rgba" if f.ty.size() == 4 => Role::Rgb,
        _ => Role::Other,
    };
    let r: Vec<Role> = fields.iter().map(role).collect();
    for (axis, name) in ["x", "y", "z"].iter().enumerate() {
        if !r.contains(&Role::Axis(axis)) {
            let have: Vec<&str> = fields.iter().map(|f| f.name.as_str()).collect();
            return Err(at_line(file, line, format!("FIELDS has no {name:?} (has: {})", have.join(" ")))
                .expected_found(format!("field {name}"), have.join(" ")));
        }
    }
    Ok(r)
}

struct Sink {
    roles: Vec<Role>,
    has_normals: bool,
    cloud: PointCloud,
}

impl Sink {
    fn new(roles: Vec<Role>, capacity: usize) -> Self {
        let has_normals = (0..3).all(|a| roles.contains(&Role::Normal(a)));
        let has_rgb = roles.contains(&Role::Rgb);
        let cloud = PointCloud {
            points: Vec::with_capacity(capacity),
            normals: has_normals.then(|| Vec::with_capacity(capacity)),
            colors: has_rgb.then(|| Vec::with_capacity(capacity)),
            camera: None,
            viewpoint: None,
        };
        Sink { roles, has_normals, cloud }
    }

    /// `value(i)` is field i's first value; `bits(i)` its raw 32 bits (packed rgb).
    fn push(&mut self, value: impl Fn(usize) -> f64, bits: impl Fn(usize) -> u32) {
        let (mut p, mut n, mut c) = ([f32::NAN; 3], [f32::NAN; 3], None);
        for (i, r) in self.roles.iter().enumerate() {
            match *r {
                Role::Axis(a) => p[a % 3] = value(i) as f32,
                Role::Normal(a) => n[a % 3] = value(i) as f32,
                Role::Rgb => {
                    let b = bits(i);
                    c = Some([(b >> 16) as u8, (b >> 8) as u8, b as u8]);
                }
                Role::Other => {}
            }
        }
        self.cloud.points.push(p);
        if self.has_normals {
            self.cloud.normals.get_or_insert_default().push(n);
        }
        if let Some(colors) = self.cloud.colors.as_mut() {
            colors.push(c.unwrap_or_default());
        }
    }
}

/// The most points the header lets the body hold, refused beyond `max_points`, and the bytes a
/// binary_compressed body inflates to (header and size words only).
pub(super) fn holdable_points(file: &str, bytes: &[u8], max_points: usize) -> Result<(usize, u64)> {
    let h = parse_header(file, bytes)?;
    let count = check_declared(file, h.points, max_points)?;
    let stride: usize = h.fields.iter().map(|f| f.ty.size() * f.count).sum();
    let body = bytes.get(h.body..).unwrap_or_default();
    Ok(match h.data {
        Data::Ascii => (safe_capacity(count, body.len(), 6), 0),
        Data::Binary => (safe_capacity(count, body.len(), stride), 0),
        // What `decompress` would reserve: the declared size, once it passed its checks.
        Data::Compressed => (count, count.saturating_mul(stride) as u64),
    })
}

pub(super) fn parse(file: &str, bytes: &[u8], max_points: usize) -> Result<PointCloud> {
    let h = parse_header(file, bytes)?;
    let roles = roles(file, &h.fields, h.body_line.saturating_sub(1))?;
    let count = check_declared(file, h.points, max_points)?;
    let stride: usize = h.fields.iter().map(|f| f.ty.size() * f.count).sum();
    let body = bytes.get(h.body..).unwrap_or_default();
    let read = match h.data {
        Data::Ascii => read_ascii(file, body, h.body_line, &h.fields, roles, count),
        Data::Binary => {
            let need = count.checked_mul(stride).filter(|&n| n <= body.len());
            let Some(data) = need.and_then(|n| body.get(..n)) else {
                let done = body.len() / stride.max(1);
                return Err(at_offset(
                    file,
                    bytes.len(),
                    format!("binary data ends after {done} of {count} points"),
                )
                .with("index", done)
                .expected_found(
                    format!("{count} points of {stride} bytes"),
                    format!("{done} complete points"),
                ));
            };
            let mut sink = Sink::new(roles, count);
            for rec in data.chunks_exact(stride.max(1)) {
                let at = |i: usize| h.fields.get(i).and_then(|f| rec.get(f.offset..)).unwrap_or_default();
                let val =
                    |i: usize| h.fields.get(i).and_then(|f| f.ty.read(at(i), false)).unwrap_or(f64::NAN);
                sink.push(val, |i| Scalar::read_bits32(at(i)).unwrap_or(0));
            }
            Ok(sink.cloud)
        }
        Data::Compressed => {
            let data = decompress(file, body, h.body, count, stride)?;
            // Compressed PCD stores each field's values contiguously (structure of arrays).
            let mut starts = Vec::with_capacity(h.fields.len());
            let mut start = 0usize;
            for f in &h.fields {
                starts.push((start, f.ty.size() * f.count));
                start += f.ty.size() * f.count * count;
            }
            let mut sink = Sink::new(roles, count);
            for k in 0..count {
                let at = |i: usize| {
                    starts.get(i).and_then(|&(s, len)| data.get(s + k * len..)).unwrap_or_default()
                };
                let val =
                    |i: usize| h.fields.get(i).and_then(|f| f.ty.read(at(i), false)).unwrap_or(f64::NAN);
                sink.push(val, |i| Scalar::read_bits32(at(i)).unwrap_or(0));
            }
            Ok(sink.cloud)
        }
    };
    read.map(|cloud| PointCloud { viewpoint: h.viewpoint, ..cloud })
}

fn read_ascii(
    file: &str,
    body: &[u8],
    first: usize,
    fields: &[Field],
    roles: Vec<Role>,
    count: usize,
) -> Result<PointCloud> {
    let text = as_text(file, body, first, 0)?;
    let width: usize = fields.iter().map(|f| f.count).sum();
    let mut sink = Sink::new(roles, safe_capacity(count, text.len(), 6));
    let mut lines = numbered_lines(text, first).filter(|(_, l)| !l.trim().is_empty());
    let mut last = first;
    let mut vals: Vec<(f64, u32)> = Vec::with_capacity(fields.len());
    for index in 0..count {
        let Some((n, line)) = lines.next() else {
            return Err(at_line(file, last, format!("file ends after {index} of {count} points"))
                .with("index", index)
                .expected_found(format!("{count} point lines"), format!("{index} lines")));
        };
        last = n;
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() != width {
            return Err(at_line(
                file,
                n,
                format!("point {index}: expected {width} values, found {}", toks.len()),
            )
            .with("index", index)
            .expected_found(format!("{width} values"), format!("{} values", toks.len())));
        }
        vals.clear();
        let mut t = 0usize;
        for f in fields {
            let tok = toks.get(t).copied().unwrap_or("");
            t += f.count;
            let v = if f.ty.is_float() {
                tok.parse::<f64>().ok()
            } else {
                tok.parse::<i128>().ok().map(|i| i as f64)
            };
            let Some(v) = v else {
                let expected = if f.ty.is_float() { "a number" } else { "an integer" };
                return Err(at_column(
                    file,
                    n,
                    column_of(line, tok),
                    format!("field {:?} is {}: expected {expected}", f.name, shown(tok)),
                )
                .with("index", index)
                .expected_found(expected, tok));
            };
            let bits = if f.ty == Scalar::F32 { (v as f32).to_bits() } else { v as u32 };
            vals.push((v, bits));
        }
        let get = |i: usize| vals.get(i).copied().unwrap_or((f64::NAN, 0));
        sink.push(|i| get(i).0, |i| get(i).1);
    }
    Ok(sink.cloud)
}

/// binary_compressed: u32 compressed size, u32 uncompressed size, then LZF data.
fn decompress(file: &str, body: &[u8], base: usize, count: usize, stride: usize) -> Result<Vec<u8>> {
    let word = |at: usize| Scalar::read_bits32(body.get(at..).unwrap_or_default());
    let (Some(packed), Some(unpacked)) = (word(0), word(4)) else {
        return Err(at_offset(file, base, "binary_compressed data has no size words")
            .expected_found("two u32 sizes", format!("{} bytes", body.len())));
    };
    let (packed, unpacked) = (packed as usize, unpacked as usize);
    let expected = count.saturating_mul(stride);
    if unpacked != expected {
        return Err(at_offset(
            file,
            base + 4,
            format!("uncompressed size {unpacked} does not match {count} points of {stride} bytes"),
        )
        .expected_found(expected, unpacked));
    }
    let Some(input) = body.get(8..).and_then(|b| b.get(..packed)) else {
        return Err(at_offset(file, base, format!("compressed size {packed} runs past the end of the file"))
            .expected_found(format!("{packed} bytes"), format!("{} bytes", body.len().saturating_sub(8))));
    };
    // LZF expands at most ~88x (a 3-byte back reference yields 264 bytes); a larger claim is a
    // lie, so it is refused before reserving memory for it.
    if unpacked / 100 > packed.saturating_add(16) {
        return Err(at_offset(
            file,
            base + 4,
            format!("uncompressed size {unpacked} is impossible for {packed} LZF bytes"),
        )
        .expected_found(format!("at most {} bytes", packed.saturating_mul(100)), unpacked));
    }
    lzf_decompress(input, unpacked).map_err(|at| {
        at_offset(file, base + 8 + at, "corrupt LZF data in binary_compressed PCD")
            .expected_found("valid LZF stream", "corrupt data")
    })
}

/// LZF (liblzf) decompression into exactly `len` bytes; `Err(i)` names the bad input byte.
fn lzf_decompress(input: &[u8], len: usize) -> std::result::Result<Vec<u8>, usize> {
    let mut out: Vec<u8> = Vec::with_capacity(len);
    let mut i = 0usize;
    while i < input.len() {
        let start = i;
        let ctrl = usize::from(*input.get(i).ok_or(start)?);
        i += 1;
        if ctrl < 32 {
            let run = input.get(i..i + ctrl + 1).ok_or(start)?;
            if out.len() + run.len() > len {
                return Err(start);
            }
            out.extend_from_slice(run);
            i += ctrl + 1;
        } else {
            let mut n = ctrl >> 5;
            if n == 7 {
                n += usize::from(*input.get(i).ok_or(start)?);
                i += 1;
            }
            n += 2;
            let back = ((ctrl & 0x1f) << 8) + usize::from(*input.get(i).ok_or(start)?) + 1;
            i += 1;
            let from = out.len().checked_sub(back).ok_or(start)?;
            if out.len() + n > len {
                return Err(start);
            }
            // Byte by byte: the source may overlap what is being written (run-length copies).
            for k in from..from + n {
                let b = *out.get(k).ok_or(start)?;
                out.push(b);
            }
        }
    }
    if out.len() == len { Ok(out) } else { Err(input.len()) }
}

#[cfg(test)]
#[path = "pcd_tests.rs"]
pub(super) mod tests;
