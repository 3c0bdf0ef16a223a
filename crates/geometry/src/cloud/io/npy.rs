//! NumPy .npy reader: float32/float64 in either byte order, C or Fortran order, shape (N, 3)
//! for xyz or (N, 6) for xyz + rgb (0..1 or 0..255, decided per file as for text).
//!
//! Hand-written rather than built on `npyz` (0.9.1, evaluated): the header is one short Python
//! dict literal and the data one flat array, so a reader is ~150 lines, whereas `npyz` multiplies
//! shape entries without overflow checks (a hostile shape panics in debug builds), its
//! `NpyData::to_vec` path unwraps per-item reads, and its errors are `io::Error`s that carry no
//! byte offset. Owning the code keeps the no-panic guarantee checkable by our property tests.

use super::common::{ExpectedFound, Scalar, at_offset, check_declared, colors_from_numbers};
use crate::cloud::PointCloud;
use crate::error::Result;

const MAGIC: &[u8] = b"\x93NUMPY";

#[derive(Debug, PartialEq)]
enum Val {
    Str(String),
    Bool(bool),
    Tuple(Vec<u64>),
}

/// A minimal parser for the header dict: `{'descr': '<f4', 'fortran_order': False, 'shape': (N, 3), }`.
/// `Err(i)` is the character index where it stopped making sense.
fn parse_dict(s: &str) -> std::result::Result<Vec<(String, Val)>, usize> {
    let b = s.as_bytes();
    let mut i = 0usize;
    let ws = |i: &mut usize| {
        while b.get(*i).is_some_and(|c| c.is_ascii_whitespace()) {
            *i += 1;
        }
    };
    let eat = |i: &mut usize, c: u8| -> std::result::Result<(), usize> {
        if b.get(*i) == Some(&c) {
            *i += 1;
            Ok(())
        } else {
            Err(*i)
        }
    };
    let string = |i: &mut usize| -> std::result::Result<String, usize> {
        let q = *b.get(*i).filter(|&&q| q == b'\'' || q == b'"').ok_or(*i)?;
        let start = *i + 1;
        let len = b.get(start..).and_then(|r| r.iter().position(|&c| c == q)).ok_or(*i)?;
        *i = start + len + 1;
        s.get(start..start + len).map(str::to_string).ok_or(start)
    };
    let mut out = Vec::new();
    ws(&mut i);
    eat(&mut i, b'{')?;
    loop {
        ws(&mut i);
        if eat(&mut i, b'}').is_ok() {
            return Ok(out);
        }
        let key = string(&mut i)?;
        ws(&mut i);
        eat(&mut i, b':')?;
        ws(&mut i);
        let val = match b.get(i) {
            Some(b'\'' | b'"') => Val::Str(string(&mut i)?),
            Some(b'T') if s.get(i..i + 4) == Some("True") => {
                i += 4;
                Val::Bool(true)
            }
            Some(b'F') if s.get(i..i + 5) == Some("False") => {
                i += 5;
                Val::Bool(false)
            }
            Some(b'(') => {
                i += 1;
                let mut dims = Vec::new();
                loop {
                    ws(&mut i);
                    if eat(&mut i, b')').is_ok() {
                        break;
                    }
                    let start = i;
                    while b.get(i).is_some_and(u8::is_ascii_digit) {
                        i += 1;
                    }
                    dims.push(s.get(start..i).and_then(|d| d.parse::<u64>().ok()).ok_or(start)?);
                    ws(&mut i);
                    if eat(&mut i, b',').is_err() {
                        eat(&mut i, b')')?;
                        break;
                    }
                }
                Val::Tuple(dims)
            }
            _ => return Err(i),
        };
        out.push((key, val));
        ws(&mut i);
        if eat(&mut i, b',').is_err() {
            ws(&mut i);
            eat(&mut i, b'}')?;
            return Ok(out);
        }
    }
}

/// What an NPY header says: the element type and byte order, the layout, the shape, and where
/// the data begins.
struct Header {
    ty: Scalar,
    big: bool,
    fortran: bool,
    shape: Vec<u64>,
    data_start: usize,
    /// Where the header text starts, for error offsets.
    start: usize,
}

fn header(file: &str, bytes: &[u8]) -> Result<Header> {
    if !bytes.starts_with(MAGIC) {
        return Err(at_offset(file, 0, "not an NPY file").expected_found("\\x93NUMPY", "other bytes"));
    }
    let major = bytes.get(6).copied().unwrap_or(0);
    let (len_size, header_len) = match major {
        1 => (2, Scalar::U16.read(bytes.get(8..).unwrap_or_default(), false)),
        2 | 3 => (4, Scalar::U32.read(bytes.get(8..).unwrap_or_default(), false)),
        v => {
            return Err(at_offset(file, 6, format!("unknown NPY version {v}")).expected_found("1, 2 or 3", v));
        }
    };
    let start: usize = 8 + len_size;
    let header = header_len
        .map(|n| n as usize)
        .and_then(|n| bytes.get(start..start.checked_add(n)?).map(|h| (h, start + n)));
    let Some((header, data_start)) = header else {
        return Err(at_offset(file, 8, "NPY header runs past the end of the file")
            .expected_found("a complete header", format!("{} bytes", bytes.len())));
    };
    let text = String::from_utf8_lossy(header);
    let dict = parse_dict(&text).map_err(|i| {
        at_offset(file, start + i, "malformed NPY header dict")
            .expected_found("{'descr': ..., 'fortran_order': ..., 'shape': (...)}", text.trim())
    })?;
    let get = |k: &str| dict.iter().find(|(key, _)| key == k).map(|(_, v)| v);
    let missing = |k: &str| {
        at_offset(file, start, format!("NPY header has no valid {k:?}")).expected_found(k, text.trim())
    };
    let Some(Val::Str(descr)) = get("descr") else { return Err(missing("descr")) };
    let (ty, big) = match descr.as_str() {
        "<f4" | "=f4" => (Scalar::F32, false),
        ">f4" => (Scalar::F32, true),
        "<f8" | "=f8" => (Scalar::F64, false),
        ">f8" => (Scalar::F64, true),
        other => {
            return Err(at_offset(
                file,
                start,
                format!("unsupported dtype {other:?}: expected float32 or float64"),
            )
            .expected_found("<f4, >f4, <f8 or >f8", other));
        }
    };
    let Some(Val::Bool(fortran)) = get("fortran_order") else { return Err(missing("fortran_order")) };
    let Some(Val::Tuple(shape)) = get("shape") else { return Err(missing("shape")) };
    Ok(Header { ty, big, fortran: *fortran, shape: shape.clone(), data_start, start })
}

/// A C-order float array of any shape, as f32 (the generator's latents). At most
/// `max_values` values; Fortran order is refused.
pub fn read_array(file: &str, bytes: &[u8], max_values: usize) -> Result<(Vec<usize>, Vec<f32>)> {
    let h = header(file, bytes)?;
    if h.fortran {
        return Err(at_offset(file, h.start, "Fortran-order arrays are not supported")
            .expected_found("'fortran_order': False", "True"));
    }
    let n = h.shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d)).filter(|&n| n as usize <= max_values);
    let Some(n) = n.map(|n| n as usize) else {
        return Err(at_offset(
            file,
            h.start,
            format!("shape {:?} holds more than {max_values} values", h.shape),
        ));
    };
    let size = h.ty.size();
    let data = bytes.get(h.data_start..).unwrap_or_default();
    if data.len() != n * size {
        return Err(at_offset(file, bytes.len(), "the data does not match the shape")
            .expected_found(format!("{} bytes", n * size), format!("{} bytes", data.len())));
    }
    let values = data.chunks_exact(size).map(|c| h.ty.read(c, h.big).unwrap_or(f64::NAN) as f32).collect();
    Ok((h.shape.iter().map(|&d| d as usize).collect(), values))
}

/// A little-endian f32 C-order array as NPY bytes (version 1, header padded to 64 bytes).
pub fn encode_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let tuple = if dims.len() == 1 { format!("{},", dims[0]) } else { dims.join(", ") };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({tuple}), }}");
    // Magic (6) + version (2) + length (2) + header + newline, padded to a multiple of 64.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat(total.next_multiple_of(64) - total));
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + data.len() * 4);
    bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    bytes
}

/// Read an array file (see [`read_array`]); a bad file is an invalid argument naming it.
pub fn read_f32(path: &std::path::Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| crate::error::Error::io(path, &e))?;
    read_array(&path.display().to_string(), &bytes, 1 << 28)
        .map_err(|e| crate::error::Error { code: crate::error::ErrorCode::InvalidArgument, ..e })
}

/// Write an array file (see [`encode_f32`]).
pub fn write_f32(path: &std::path::Path, shape: &[usize], data: &[f32]) -> Result<()> {
    std::fs::write(path, encode_f32(shape, data)).map_err(|e| crate::error::Error::io(path, &e))
}

/// The most rows the header lets the data hold, refused beyond `max_points` (header only).
pub(super) fn holdable_points(file: &str, bytes: &[u8], max_points: usize) -> Result<usize> {
    let h = header(file, bytes)?;
    let (rows, cols) = match h.shape[..] {
        [n, c] => (n, c as usize),
        _ => return Ok(0),
    };
    let n = check_declared(file, rows, max_points)?;
    let data = bytes.len().saturating_sub(h.data_start);
    Ok(super::common::safe_capacity(n, data, cols.saturating_mul(h.ty.size())))
}

pub(super) fn parse(file: &str, bytes: &[u8], max_points: usize) -> Result<PointCloud> {
    let h = header(file, bytes)?;
    let (ty, big, fortran, shape, data_start, start) =
        (h.ty, h.big, &h.fortran, h.shape, h.data_start, h.start);
    let (rows, cols) = match shape[..] {
        [n, c @ (3 | 6)] => (n, c as usize),
        _ => {
            let found = format!("{shape:?}");
            return Err(at_offset(
                file,
                start,
                format!("shape {found}: expected (N, 3) xyz or (N, 6) xyz+rgb"),
            )
            .expected_found("(N, 3) or (N, 6)", found));
        }
    };
    let n = check_declared(file, rows, max_points)?;
    let data = bytes.get(data_start..).unwrap_or_default();
    let need = n.checked_mul(cols * ty.size()).filter(|&need| need <= data.len());
    let Some(data) = need.and_then(|need| data.get(..need)) else {
        let row = cols * ty.size();
        let done = if *fortran { 0 } else { data.len() / row };
        return Err(at_offset(
            file,
            bytes.len(),
            format!(
                "data ends after {} of {} bytes ({done} of {n} rows complete)",
                data.len(),
                n.saturating_mul(row)
            ),
        )
        .with("index", done)
        .expected_found(format!("{n} rows of {cols} values"), format!("{} bytes", data.len())));
    };
    let size = ty.size();
    let value = |r: usize, c: usize| {
        let k = if *fortran { c * n + r } else { r * cols + c };
        data.get(k * size..).and_then(|b| ty.read(b, big)).unwrap_or(f64::NAN)
    };
    let points = (0..n).map(|r| [0, 1, 2].map(|c| value(r, c) as f32)).collect();
    let colors = (cols == 6).then(|| {
        let raw: Vec<[f64; 3]> = (0..n).map(|r| [3, 4, 5].map(|c| value(r, c))).collect();
        colors_from_numbers(&raw)
    });
    Ok(PointCloud { points, normals: None, colors, camera: None, viewpoint: None })
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::error::ErrorCode;

    /// Build an .npy file from row-major values.
    pub(crate) fn npy(descr: &str, fortran: bool, shape: (usize, usize), rows: &[f64]) -> Vec<u8> {
        let mut dict = format!(
            "{{'descr': '{descr}', 'fortran_order': {}, 'shape': ({}, {}), }}",
            if fortran { "True" } else { "False" },
            shape.0,
            shape.1
        );
        while (10 + dict.len() + 1) % 64 != 0 {
            dict.push(' ');
        }
        dict.push('\n');
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&[1, 0]);
        out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        out.extend_from_slice(dict.as_bytes());
        let order: Vec<f64> = if fortran {
            (0..shape.1).flat_map(|c| (0..shape.0).map(move |r| rows[r * shape.1 + c])).collect()
        } else {
            rows.to_vec()
        };
        for v in order {
            match descr {
                "<f4" => out.extend_from_slice(&(v as f32).to_le_bytes()),
                ">f4" => out.extend_from_slice(&(v as f32).to_be_bytes()),
                "<f8" => out.extend_from_slice(&v.to_le_bytes()),
                ">f8" => out.extend_from_slice(&v.to_be_bytes()),
                _ => out.extend_from_slice(&(v as i32).to_le_bytes()),
            }
        }
        out
    }

    #[test]
    fn reads_all_dtypes_and_orders() {
        let rows = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        for descr in ["<f4", ">f4", "<f8", ">f8"] {
            for fortran in [false, true] {
                let c = parse("a.npy", &npy(descr, fortran, (2, 3), &rows), 10).unwrap();
                assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], "{descr} {fortran}");
            }
        }
    }

    #[test]
    fn six_columns_are_colours() {
        let c = parse("a.npy", &npy("<f8", false, (1, 6), &[1.0, 2.0, 3.0, 0.0, 0.5, 1.0]), 10).unwrap();
        assert_eq!(c.colors.unwrap(), vec![[0, 128, 255]]);
    }

    #[test]
    fn rejects_bad_dtype_shape_and_truncation() {
        let e = parse("a.npy", &npy("<i4", false, (2, 3), &[0.0; 6]), 10).unwrap_err();
        assert!(e.message.contains("dtype \"<i4\""), "{}", e.message);
        let e = parse("a.npy", &npy("<f4", false, (3, 2), &[0.0; 6]), 10).unwrap_err();
        assert!(e.message.contains("shape [3, 2]"), "{}", e.message);
        let mut f = npy("<f4", false, (2, 3), &[0.0; 6]);
        f.truncate(f.len() - 5);
        let e = parse("a.npy", &f, 10).unwrap_err();
        assert!(e.message.contains("1 of 2 rows complete"), "{}", e.message);
        let e = parse("a.npy", &npy("<f4", false, (11, 3), &[0.0; 33]), 10).unwrap_err();
        assert_eq!(e.code, ErrorCode::PayloadTooLarge);
    }

    #[test]
    fn arrays_of_any_shape_round_trip() {
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5).collect();
        let bytes = encode_f32(&[1, 2, 3, 4], &data);
        assert_eq!((bytes.len() - 24 * 4) % 64, 0, "header padded to 64");
        assert_eq!(read_array("x.npy", &bytes, 100).unwrap(), (vec![1, 2, 3, 4], data));
        assert!(read_array("x.npy", &bytes, 10).is_err(), "over the value limit");
        assert!(read_array("x.npy", &bytes[..bytes.len() - 4], 100).is_err(), "truncated");
    }

    #[test]
    fn huge_shape_does_not_allocate() {
        let f = npy("<f4", false, (99_999_999_999_999_999, 3), &[0.0; 6]);
        let e = parse("a.npy", &f, usize::MAX).unwrap_err();
        assert!(e.message.contains("data ends"), "{}", e.message);
    }
}
