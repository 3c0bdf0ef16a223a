//! PLY reader: ascii, binary_little_endian and binary_big_endian.
//!
//! Hand-written rather than built on `ply-rs-bw` (4.0.1, evaluated): its errors carry a line
//! index at most (for a binary body, a record count), never the byte offset of the damage; each
//! property of each record goes through a name-keyed setter (`set_float("x", v)`) over a `Read`
//! stream, and every element, faces included, is collected into a `Vec`, where we want three to
//! nine vertex columns at memory speed. The subset needed here is small, and owning it lets every
//! size be checked against the byte length before anything is allocated.

use super::common::{
    ExpectedFound, Scalar, as_text, at_column, at_line, at_offset, channel_from, check_declared, column_of,
    numbered_lines, safe_capacity, shown,
};
use crate::cloud::PointCloud;
use crate::error::{Error, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Ascii,
    LittleEndian,
    BigEndian,
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
    line: usize,
}

impl Element {
    /// Record size when the element has no list property.
    fn fixed_size(&self) -> Option<usize> {
        self.props.iter().try_fold(0usize, |acc, p| match p.kind {
            Kind::Scalar(s) => acc.checked_add(s.size()),
            Kind::List { .. } => None,
        })
    }

    /// The fewest bytes a record can take (a list counts its length field only).
    fn min_size(&self) -> usize {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => s.size(),
                Kind::List { count, .. } => count.size(),
            })
            .sum()
    }
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    /// Byte offset of the body, just past the `end_header` line.
    body: usize,
    /// Number of the first body line (for ascii messages).
    body_line: usize,
}

const TYPES: &str = "char/int8, uchar/uint8, short/int16, ushort/uint16, int/int32, uint/uint32, \
                     float/float32, double/float64";

fn scalar_type(name: &str) -> Option<Scalar> {
    Some(match name {
        "char" | "int8" => Scalar::I8,
        "uchar" | "uint8" => Scalar::U8,
        "short" | "int16" => Scalar::I16,
        "ushort" | "uint16" => Scalar::U16,
        "int" | "int32" => Scalar::I32,
        "uint" | "uint32" => Scalar::U32,
        "float" | "float32" => Scalar::F32,
        "double" | "float64" => Scalar::F64,
        _ => return None,
    })
}

fn parse_header(file: &str, bytes: &[u8]) -> Result<Header> {
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        line_no += 1;
        let rest = bytes.get(pos..).unwrap_or_default();
        let Some(nl) = rest.iter().position(|&b| b == b'\n') else {
            return Err(at_line(file, line_no, "header has no end_header line")
                .with("offset", bytes.len())
                .expected_found("end_header", "end of file"));
        };
        let raw = rest.get(..nl).unwrap_or_default();
        let line = as_text(file, raw, line_no, pos)?;
        let line = line.strip_suffix('\r').unwrap_or(line);
        pos += nl + 1;
        let mut tok = line.split_whitespace();
        let keyword = tok.next().unwrap_or("");
        let args: Vec<&str> = tok.collect();
        let bad = |expected: &str| {
            at_line(file, line_no, format!("expected {expected}, found {}", shown(line)))
                .expected_found(expected, line)
        };
        if line_no == 1 {
            if line.trim() != "ply" {
                return Err(bad("\"ply\""));
            }
            continue;
        }
        match keyword {
            "" | "comment" | "obj_info" => {}
            "format" => {
                encoding = Some(match args.first().copied() {
                    Some("ascii") => Encoding::Ascii,
                    Some("binary_little_endian") => Encoding::LittleEndian,
                    Some("binary_big_endian") => Encoding::BigEndian,
                    _ => return Err(bad("format ascii|binary_little_endian|binary_big_endian 1.0")),
                });
            }
            "element" => {
                let [name, count] = args[..] else { return Err(bad("element <name> <count>")) };
                let count = count.parse::<u64>().map_err(|_| bad("element <name> <count>"))?;
                elements.push(Element { name: name.to_string(), count, props: Vec::new(), line: line_no });
            }
            "property" => {
                let Some(element) = elements.last_mut() else {
                    return Err(bad("an element line before the first property"));
                };
                let ty = |name: &str| {
                    scalar_type(name).ok_or_else(|| {
                        at_line(
                            file,
                            line_no,
                            format!("unsupported property type {}: expected one of {TYPES}", shown(name)),
                        )
                        .with("element", element.name.clone())
                        .expected_found(TYPES, name)
                    })
                };
                let prop = match args[..] {
                    ["list", count, item, name] => {
                        let count = ty(count)?;
                        if count.is_float() {
                            return Err(bad("an integer list count type"));
                        }
                        Property { name: name.to_string(), kind: Kind::List { count, item: ty(item)? } }
                    }
                    [t, name] if t != "list" => {
                        Property { name: name.to_string(), kind: Kind::Scalar(ty(t)?) }
                    }
                    _ => return Err(bad("property <type> <name> or property list <type> <type> <name>")),
                };
                element.props.push(prop);
            }
            "end_header" => break,
            _ => return Err(bad("a header keyword (format, element, property, comment, end_header)")),
        }
    }
    let Some(encoding) = encoding else {
        return Err(at_line(file, line_no, "header has no format line")
            .expected_found("format ascii|binary_little_endian|binary_big_endian 1.0", "end_header"));
    };
    Ok(Header { encoding, elements, body: pos, body_line: line_no + 1 })
}

/// Where the columns we keep sit among the vertex properties.
struct Columns {
    xyz: [usize; 3],
    normals: Option<[usize; 3]>,
    colors: Option<[usize; 3]>,
}

fn find_columns(file: &str, v: &Element) -> Result<Columns> {
    let find = |names: &[&str]| v.props.iter().position(|p| names.contains(&p.name.as_str()));
    let scalar_at = |i: usize| matches!(v.props.get(i).map(|p| p.kind), Some(Kind::Scalar(_)));
    let triple = |names: [&[&str]; 3]| -> Option<[usize; 3]> {
        let t = [find(names[0])?, find(names[1])?, find(names[2])?];
        t.iter().all(|&i| scalar_at(i)).then_some(t)
    };
    let mut xyz = [0usize; 3];
    for (slot, axis) in xyz.iter_mut().zip(["x", "y", "z"]) {
        *slot = match find(&[axis]) {
            Some(i) if scalar_at(i) => i,
            found => {
                let have: Vec<&str> = v.props.iter().map(|p| p.name.as_str()).collect();
                let what = if found.is_some() { "is a list" } else { "is missing" };
                return Err(at_line(
                    file,
                    v.line,
                    format!("vertex property {axis:?} {what} (vertex has: {})", have.join(" ")),
                )
                .with("element", "vertex")
                .expected_found(format!("scalar property {axis}"), have.join(" ")));
            }
        };
    }
    Ok(Columns {
        xyz,
        normals: triple([&["nx", "normal_x"], &["ny", "normal_y"], &["nz", "normal_z"]]),
        colors: triple([
            &["red", "diffuse_red", "r"],
            &["green", "diffuse_green", "g"],
            &["blue", "diffuse_blue", "b"],
        ]),
    })
}

/// The cloud being filled, with the per-vertex conversion shared by ascii and binary.
struct Sink<'c> {
    cols: &'c Columns,
    types: Vec<Scalar>,
    cloud: PointCloud,
}

impl<'c> Sink<'c> {
    fn new(cols: &'c Columns, v: &Element, capacity: usize) -> Self {
        let types =
            v.props.iter().map(|p| if let Kind::Scalar(s) = p.kind { s } else { Scalar::U8 }).collect();
        let cloud = PointCloud {
            points: Vec::with_capacity(capacity),
            normals: cols.normals.map(|_| Vec::with_capacity(capacity)),
            colors: cols.colors.map(|_| Vec::with_capacity(capacity)),
            camera: None,
            viewpoint: None,
        };
        Sink { cols, types, cloud }
    }

    /// `get(i)` yields property i of the current vertex.
    #[inline]
    fn push(&mut self, get: impl Fn(usize) -> f64) {
        let c = self.cols;
        self.cloud.points.push(c.xyz.map(|i| get(i) as f32));
        if let (Some(idx), Some(n)) = (c.normals, self.cloud.normals.as_mut()) {
            n.push(idx.map(|i| get(i) as f32));
        }
        if let (Some(idx), Some(out)) = (c.colors, self.cloud.colors.as_mut()) {
            let t = &self.types;
            out.push(idx.map(|i| channel_from(get(i), t.get(i).copied().unwrap_or(Scalar::U8))));
        }
    }
}

/// The most vertices the header lets the body hold, refused beyond `max_points` (header only).
pub(super) fn holdable_points(file: &str, bytes: &[u8], max_points: usize) -> Result<usize> {
    let h = parse_header(file, bytes)?;
    let Some(v) = h.elements.iter().find(|e| e.name == "vertex") else { return Ok(0) };
    let count = check_declared(file, v.count, max_points)?;
    let min_record = if h.encoding == Encoding::Ascii { 6 } else { v.min_size() };
    Ok(safe_capacity(count, bytes.len().saturating_sub(h.body), min_record))
}

pub(super) fn parse(file: &str, bytes: &[u8], max_points: usize) -> Result<PointCloud> {
    let h = parse_header(file, bytes)?;
    let Some(vi) = h.elements.iter().position(|e| e.name == "vertex") else {
        let names: Vec<&str> = h.elements.iter().map(|e| e.name.as_str()).collect();
        return Err(Error::invalid_cloud(file, "header declares no vertex element")
            .expected_found("element vertex <count>", names.join(" ")));
    };
    let v = h.elements.get(vi).ok_or_else(|| Error::internal("vertex index"))?;
    let cols = find_columns(file, v)?;
    let count = check_declared(file, v.count, max_points)?;
    let before = h.elements.get(..vi).unwrap_or_default();
    let body = bytes.get(h.body..).unwrap_or_default();
    match h.encoding {
        Encoding::Ascii => read_ascii(file, body, h.body_line, before, v, &cols, count),
        e => read_binary(file, bytes, h.body, e == Encoding::BigEndian, before, v, &cols, count),
    }
}

fn truncated(file: &str, e: &Element, offset: usize, complete: usize) -> Error {
    at_offset(
        file,
        offset,
        format!(
            "binary body ends inside element {:?}: {complete} of {} {} records complete",
            e.name, e.count, e.name
        ),
    )
    .with("element", e.name.clone())
    .with("index", complete)
    .with("complete", complete)
    .expected_found(format!("{} {} records", e.count, e.name), format!("{complete} complete records"))
}

/// Walks one record of an element with list properties starting at `pos`; returns its end, or
/// `None` if it runs past the data. `seen(i, value_offset)` is told where scalar i lies.
fn walk_record(
    bytes: &[u8],
    mut pos: usize,
    e: &Element,
    big: bool,
    mut seen: impl FnMut(usize, usize),
) -> std::result::Result<usize, ListError> {
    for (i, p) in e.props.iter().enumerate() {
        match p.kind {
            Kind::Scalar(s) => {
                seen(i, pos);
                pos = pos.checked_add(s.size()).filter(|&end| end <= bytes.len()).ok_or(ListError::Short)?;
            }
            Kind::List { count, item } => {
                let n = bytes.get(pos..).and_then(|b| count.read(b, big)).ok_or(ListError::Short)?;
                if !(0.0..=u32::MAX as f64).contains(&n) {
                    return Err(ListError::BadCount(pos, n));
                }
                let len = (n as usize).checked_mul(item.size()).ok_or(ListError::Short)?;
                pos = pos
                    .checked_add(count.size())
                    .and_then(|p| p.checked_add(len))
                    .filter(|&end| end <= bytes.len())
                    .ok_or(ListError::Short)?;
            }
        }
    }
    Ok(pos)
}

enum ListError {
    Short,
    BadCount(usize, f64),
}

/// Moves `pos` past all records of `e`, or says where the data ran out.
fn skip_binary(file: &str, bytes: &[u8], pos: usize, e: &Element, big: bool) -> Result<usize> {
    let left = bytes.len().saturating_sub(pos);
    if let Some(size) = e.fixed_size() {
        let need = usize::try_from(e.count).ok().and_then(|n| n.checked_mul(size));
        return match need {
            Some(need) if need <= left => Ok(pos + need),
            _ => Err(truncated(file, e, bytes.len(), left.checked_div(size).unwrap_or(0))),
        };
    }
    let mut pos = pos;
    for i in 0..e.count {
        pos = walk_record(bytes, pos, e, big, |_, _| {}).map_err(|err| list_error(file, e, i, err, bytes))?;
    }
    Ok(pos)
}

fn list_error(file: &str, e: &Element, index: u64, err: ListError, bytes: &[u8]) -> Error {
    match err {
        ListError::Short => truncated(file, e, bytes.len(), usize::try_from(index).unwrap_or(usize::MAX)),
        ListError::BadCount(at, n) => {
            at_offset(file, at, format!("{} {index}: list length {n} is not valid", e.name))
                .with("element", e.name.clone())
                .with("index", index)
                .expected_found("a list length from 0 to 4294967295", n)
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn read_binary(
    file: &str,
    bytes: &[u8],
    body: usize,
    big: bool,
    before: &[Element],
    v: &Element,
    cols: &Columns,
    count: usize,
) -> Result<PointCloud> {
    let mut pos = body;
    for e in before {
        pos = skip_binary(file, bytes, pos, e, big)?;
    }
    let left = bytes.len().saturating_sub(pos);
    if let Some(stride) = v.fixed_size() {
        // Fast path: fixed stride, so the whole body is checked once and read without per-field
        // bounds failures.
        let need = count.checked_mul(stride).filter(|&n| n <= left);
        let Some(data) = need.and_then(|n| bytes.get(pos..pos + n)) else {
            return Err(truncated(file, v, bytes.len(), left / stride.max(1)));
        };
        let mut offsets = Vec::with_capacity(v.props.len());
        let mut off = 0usize;
        for p in &v.props {
            offsets.push(off);
            off += if let Kind::Scalar(s) = p.kind { s.size() } else { 0 };
        }
        let mut sink = Sink::new(cols, v, count);
        let types = sink.types.clone();
        for rec in data.chunks_exact(stride.max(1)) {
            sink.push(|i| {
                let (Some(&o), Some(&t)) = (offsets.get(i), types.get(i)) else { return f64::NAN };
                rec.get(o..).and_then(|b| t.read(b, big)).unwrap_or(f64::NAN)
            });
        }
        return Ok(sink.cloud);
    }
    let mut sink = Sink::new(cols, v, safe_capacity(count, left, v.min_size()));
    let mut at = vec![0usize; v.props.len()];
    for i in 0..v.count {
        pos = walk_record(bytes, pos, v, big, |k, o| {
            if let Some(slot) = at.get_mut(k) {
                *slot = o;
            }
        })
        .map_err(|err| list_error(file, v, i, err, bytes))?;
        let types = &sink.types;
        let vals: Vec<f64> = (0..at.len())
            .map(|k| match (at.get(k), types.get(k)) {
                (Some(&o), Some(t)) => bytes.get(o..).and_then(|b| t.read(b, big)).unwrap_or(f64::NAN),
                _ => f64::NAN,
            })
            .collect();
        sink.push(|k| vals.get(k).copied().unwrap_or(f64::NAN));
    }
    Ok(sink.cloud)
}

fn read_ascii(
    file: &str,
    body: &[u8],
    first_line: usize,
    before: &[Element],
    v: &Element,
    cols: &Columns,
    count: usize,
) -> Result<PointCloud> {
    let text = as_text(file, body, first_line, 0)?;
    let mut lines = numbered_lines(text, first_line).filter(|(_, l)| !l.trim().is_empty());
    let mut last_line = first_line;
    let ended = |e: &Element, done: u64, last: usize| {
        at_line(file, last, format!("file ends after {done} of {} {} lines", e.count, e.name))
            .with("element", e.name.clone())
            .with("index", done)
            .expected_found(format!("{} {} lines", e.count, e.name), format!("{done} lines"))
    };
    for e in before {
        for done in 0..e.count {
            match lines.next() {
                Some((n, _)) => last_line = n,
                None => return Err(ended(e, done, last_line)),
            }
        }
    }
    let mut sink = Sink::new(cols, v, safe_capacity(count, text.len(), 6));
    let mut vals = vec![f64::NAN; v.props.len()];
    for index in 0..v.count {
        let Some((n, line)) = lines.next() else { return Err(ended(v, index, last_line)) };
        last_line = n;
        let mut toks = line.split_whitespace();
        let mut got = 0usize;
        for (slot, p) in vals.iter_mut().zip(&v.props) {
            let tok = toks.next().ok_or_else(|| {
                at_line(file, n, format!("vertex {index}: expected a value for {:?}, line ends", p.name))
                    .with("element", "vertex")
                    .with("index", index)
                    .expected_found(format!("{} values", v.props.len()), format!("{got} values"))
            })?;
            got += 1;
            let bad_number = |expected: &str| {
                at_column(
                    file,
                    n,
                    column_of(line, tok),
                    format!("vertex {index}: {:?} is {}: expected {expected}", p.name, shown(tok)),
                )
                .with("element", "vertex")
                .with("index", index)
                .expected_found(expected, tok)
            };
            match p.kind {
                Kind::Scalar(_) => *slot = tok.parse::<f64>().map_err(|_| bad_number("a number"))?,
                Kind::List { .. } => {
                    let len = tok.parse::<u64>().map_err(|_| bad_number("a list length"))?;
                    for _ in 0..len {
                        toks.next().ok_or_else(|| bad_number("as many list items as its length"))?;
                    }
                }
            }
        }
        if let Some(extra) = toks.next() {
            let found = got + 1 + toks.count();
            return Err(at_column(
                file,
                n,
                column_of(line, extra),
                format!(
                    "vertex {index}: extra value {}: expected {} values, found {found}",
                    shown(extra),
                    v.props.len()
                ),
            )
            .with("element", "vertex")
            .with("index", index)
            .expected_found(format!("{} values", v.props.len()), format!("{found} values")));
        }
        sink.push(|k| vals.get(k).copied().unwrap_or(f64::NAN));
    }
    Ok(sink.cloud)
}

#[cfg(test)]
#[path = "ply_tests.rs"]
pub(super) mod tests;
