//! Plain-text clouds (.xyz .txt .csv .pts): one point a line, fields separated by whitespace,
//! commas or semicolons; `#` starts a comment line; blank lines are skipped.
//!
//! Columns, when the first line is a header naming them (`x y z nx ny nz`, `X,Y,Z,R,G,B`,
//! CloudCompare's `//X,Y,Z`...), follow those names and unnamed columns are ignored. Without
//! names the column count decides: 3 = xyz, 4 = xyz + an ignored scalar (intensity), 6 = xyz +
//! rgb, 7 = xyz + intensity + rgb (the Leica .pts order). A first line holding one integer is the
//! .pts point count and is skipped. Colours are 0..255 if any colour value in the file exceeds 1,
//! else 0..1 (see `colors_from_numbers`).

use super::common::{
    ExpectedFound, as_text, at_column, at_line, colors_from_numbers, column_of, numbered_lines, shown,
};
use crate::cloud::PointCloud;
use crate::error::{Error, ErrorCode, Result};

#[derive(Debug, PartialEq, Eq)]
struct Layout {
    columns: usize,
    xyz: [usize; 3],
    normals: Option<[usize; 3]>,
    colors: Option<[usize; 3]>,
}

fn split<'a>(line: &'a str, out: &mut Vec<&'a str>) {
    out.clear();
    if line.contains([',', ';']) {
        out.extend(line.split([',', ';']).map(str::trim));
    } else {
        out.extend(line.split_whitespace());
    }
}

fn is_number(t: &str) -> bool {
    t.parse::<f64>().is_ok()
}

fn by_count(columns: usize) -> Option<Layout> {
    let rgb = match columns {
        3 | 4 => None,
        6 => Some([3, 4, 5]),
        7 => Some([4, 5, 6]),
        _ => return None,
    };
    Some(Layout { columns, xyz: [0, 1, 2], normals: None, colors: rgb })
}

/// Columns from header names, or `None` when the header does not name x, y and z.
fn by_names(names: &[&str]) -> Option<Layout> {
    let names: Vec<String> =
        names.iter().map(|n| n.trim_start_matches('/').trim_matches('"').to_ascii_lowercase()).collect();
    let find = |opts: &[&str]| names.iter().position(|n| opts.contains(&n.as_str()));
    let triple = |a: &[&str], b: &[&str], c: &[&str]| Some([find(a)?, find(b)?, find(c)?]);
    Some(Layout {
        columns: names.len(),
        xyz: triple(&["x"], &["y"], &["z"])?,
        normals: triple(&["nx", "normal_x"], &["ny", "normal_y"], &["nz", "normal_z"]),
        colors: triple(&["r", "red"], &["g", "green"], &["b", "blue"]),
    })
}

/// The most rows a text cloud can hold: every row takes at least 6 bytes (`0 0 0\n`).
pub(super) fn max_rows(bytes: &[u8]) -> usize {
    bytes.len() / 6 + 1
}

pub(super) fn parse(file: &str, bytes: &[u8], max_points: usize) -> Result<PointCloud> {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let text = as_text(file, bytes, 1, 0)?;
    let mut layout: Option<Layout> = None;
    let mut first = true;
    let mut toks: Vec<&str> = Vec::new();
    let mut nums: Vec<f64> = Vec::new();
    let mut points = Vec::new();
    let mut normals = Vec::new();
    let mut raw_colors: Vec<[f64; 3]> = Vec::new();
    for (n, line) in numbered_lines(text, 1) {
        let trimmed = line.trim();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            continue;
        }
        split(line, &mut toks);
        if first {
            first = false;
            if toks.iter().any(|t| !is_number(t)) {
                let named = by_names(&toks);
                layout = Some(named.or_else(|| by_count(toks.len())).ok_or_else(|| {
                    at_line(file, n, format!("header names {} columns and no x, y, z", toks.len()))
                        .expected_found("a header naming x y z, or 3, 4, 6 or 7 columns", toks.len())
                })?);
                continue;
            }
            if let [count] = toks[..]
                && count.parse::<u64>().is_ok()
            {
                continue;
            }
        }
        let l = match &layout {
            Some(l) => l,
            None => layout.insert(by_count(toks.len()).ok_or_else(|| {
                at_line(
                    file,
                    n,
                    format!("expected 3 (xyz), 4, 6 (xyz rgb) or 7 columns, found {}", toks.len()),
                )
                .expected_found("3, 4, 6 or 7 columns", toks.len())
            })?),
        };
        if toks.len() != l.columns {
            return Err(at_line(file, n, format!("expected {} columns, found {}", l.columns, toks.len()))
                .expected_found(format!("{} columns", l.columns), toks.len()));
        }
        // Every column must be a number, even an ignored one: a stray word means a broken line.
        nums.clear();
        for tok in &toks {
            nums.push(tok.parse::<f64>().map_err(|_| {
                at_column(file, n, column_of(line, tok), format!("expected a number, found {}", shown(tok)))
                    .expected_found("a number", tok)
            })?);
        }
        if points.len() == max_points {
            // Text has no header to count rows from: stop at the first row over the limit.
            return Err(Error::new(
                ErrorCode::PayloadTooLarge,
                format!(
                    "{file}: more than {max_points} rows (line {n}), over the limit of {max_points} points"
                ),
            )
            .with("file", file)
            .with("line", n)
            .with("limit", max_points));
        }
        let value = |i: usize| nums.get(i).copied().unwrap_or(f64::NAN);
        points.push(l.xyz.map(|i| value(i) as f32));
        if let Some(idx) = l.normals {
            normals.push(idx.map(|i| value(i) as f32));
        }
        if let Some(idx) = l.colors {
            raw_colors.push(idx.map(value));
        }
    }
    let has_normals = layout.as_ref().is_some_and(|l| l.normals.is_some());
    let has_colors = layout.as_ref().is_some_and(|l| l.colors.is_some());
    Ok(PointCloud {
        points,
        normals: has_normals.then_some(normals),
        colors: has_colors.then(|| colors_from_numbers(&raw_colors)),
        camera: None,
        viewpoint: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_whitespace_comma_and_semicolon() {
        for text in ["1 2 3\n4\t5 6\n", "1,2,3\n4, 5, 6\n", "1;2;3\r\n4;5;6\r\n", "# c\n\n1 2 3\n\n4 5 6"] {
            let c = parse("a.xyz", text.as_bytes(), 100).unwrap();
            assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], "{text:?}");
            assert!(c.colors.is_none() && c.normals.is_none());
        }
    }

    #[test]
    fn colours_scale_per_file() {
        let c = parse("a.txt", b"0 0 0 0 0.5 1\n1 1 1 1 1 1\n", 100).unwrap();
        assert_eq!(c.colors.unwrap(), vec![[0, 128, 255], [255, 255, 255]]);
        let c = parse("a.txt", b"0 0 0 0 0 1\n1 1 1 200 10 255\n", 100).unwrap();
        assert_eq!(c.colors.unwrap(), vec![[0, 0, 1], [200, 10, 255]]);
    }

    #[test]
    fn header_names_normals_and_colours() {
        let c = parse("a.csv", b"x,y,z,nx,ny,nz\n1,2,3,0,0,1\n", 100).unwrap();
        assert_eq!(c.normals.unwrap(), vec![[0.0, 0.0, 1.0]]);
        assert!(c.colors.is_none());
        let c = parse("a.txt", b"//X,Y,Z,R,G,B\n1,2,3,255,0,0\n", 100).unwrap();
        assert_eq!(c.colors.unwrap(), vec![[255, 0, 0]]);
        let c = parse("a.csv", b"a b c\n1 2 3\n", 100).unwrap();
        assert_eq!(c.points, vec![[1.0, 2.0, 3.0]]);
    }

    #[test]
    fn pts_count_line_and_intensity() {
        let c = parse("a.pts", b"2\n1 2 3 -120 10 20 30\n4 5 6 -50 40 50 60\n", 100).unwrap();
        assert_eq!(c.points.len(), 2);
        assert_eq!(c.colors.unwrap(), vec![[10, 20, 30], [40, 50, 60]]);
    }

    #[test]
    fn wrong_column_count_names_the_line() {
        let e = parse("a.xyz", b"1 2 3\n4 5 6\n7 8\n", 100).unwrap_err();
        assert_eq!(e.code, ErrorCode::InvalidPointCloud);
        assert!(e.message.contains("a.xyz") && e.message.contains("line 3"), "{}", e.message);
        assert_eq!(e.details["line"], 3);
        assert_eq!(e.details["expected"], "3 columns");
        assert_eq!(e.details["found"], "2");
        let e = parse("a.xyz", b"1 2 3 4 5\n", 100).unwrap_err();
        assert!(e.message.contains("found 5"), "{}", e.message);
    }

    #[test]
    fn non_numeric_field_names_line_and_column() {
        let e = parse("a.csv", b"x,y,z\n1,2,3\n1,abc,3\n", 100).unwrap_err();
        assert!(e.message.contains("line 3, column 3") && e.message.contains("\"abc\""), "{}", e.message);
        assert_eq!(e.details["column"], 3);
        assert_eq!(e.details["found"], "abc");
    }

    #[test]
    fn binary_is_not_text() {
        let e = parse("a.xyz", b"1 2 3\n\xff\xfe\n", 100).unwrap_err();
        assert!(e.message.contains("line 2"), "{}", e.message);
    }
}
