//! Pieces shared by the readers: scalar types, colour scaling, located errors and the guards that
//! keep an untrusted header count from turning into a large allocation.

use crate::error::{Error, ErrorCode, Result};
use std::fmt::Display;

/// A fixed-size number type as PLY, PCD and NPY describe them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    pub(super) fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::I64 | Scalar::U64 | Scalar::F64 => 8,
        }
    }

    pub(super) fn is_float(self) -> bool {
        matches!(self, Scalar::F32 | Scalar::F64)
    }

    /// Decode one value from the front of `b`; `None` when `b` is too short.
    #[inline]
    pub(super) fn read(self, b: &[u8], big_endian: bool) -> Option<f64> {
        macro_rules! get {
            ($t:ty, $n:literal) => {{
                let a: [u8; $n] = b.get(..$n)?.try_into().ok()?;
                if big_endian { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }
            }};
        }
        Some(match self {
            Scalar::I8 => f64::from(get!(i8, 1)),
            Scalar::U8 => f64::from(get!(u8, 1)),
            Scalar::I16 => f64::from(get!(i16, 2)),
            Scalar::U16 => f64::from(get!(u16, 2)),
            Scalar::I32 => f64::from(get!(i32, 4)),
            Scalar::U32 => f64::from(get!(u32, 4)),
            Scalar::I64 => get!(i64, 8) as f64,
            Scalar::U64 => get!(u64, 8) as f64,
            Scalar::F32 => f64::from(get!(f32, 4)),
            Scalar::F64 => get!(f64, 8),
        })
    }

    /// The raw 32 bits at the front of `b` (PCD packs rgb into a float's or uint's bits).
    #[inline]
    pub(super) fn read_bits32(b: &[u8]) -> Option<u32> {
        Some(u32::from_le_bytes(b.get(..4)?.try_into().ok()?))
    }
}

/// One colour channel from a stored value: float types hold 0..1, 16-bit integers the full
/// 0..65535 range, every other integer type 0..255 (clamped, since writers disagree).
#[inline]
pub(super) fn channel_from(v: f64, ty: Scalar) -> u8 {
    match ty {
        Scalar::F32 | Scalar::F64 => unit_to_u8(v),
        Scalar::U16 => (v / 257.0).round().clamp(0.0, 255.0) as u8,
        _ => byte_to_u8(v),
    }
}

#[inline]
pub(super) fn unit_to_u8(v: f64) -> u8 {
    // `as` saturates and maps NaN to 0, so no value can misbehave here.
    (v * 255.0).round().clamp(0.0, 255.0) as u8
}

#[inline]
pub(super) fn byte_to_u8(v: f64) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

/// Colours read as plain numbers (text, NPY) come either as 0..1 or as 0..255. The choice is made
/// once per file, from all its values, so that a dark 0..255 point (say 0 0 1) is not mistaken
/// for a bright 0..1 one: any value above 1 means the whole file is 0..255.
pub(super) fn colors_from_numbers(raw: &[[f64; 3]]) -> Vec<[u8; 3]> {
    let bytes = raw.iter().flatten().any(|&c| c > 1.0);
    let conv = if bytes { byte_to_u8 } else { unit_to_u8 };
    raw.iter().map(|c| [conv(c[0]), conv(c[1]), conv(c[2])]).collect()
}

/// Error at a text line (1-based), with the line in the details.
pub(super) fn at_line(file: &str, line: usize, msg: impl Display) -> Error {
    Error::invalid_cloud(file, format!("line {line}: {msg}")).with("line", line)
}

/// Error at a text line and column (both 1-based).
pub(super) fn at_column(file: &str, line: usize, column: usize, msg: impl Display) -> Error {
    Error::invalid_cloud(file, format!("line {line}, column {column}: {msg}"))
        .with("line", line)
        .with("column", column)
}

/// Error at a byte offset of a binary body.
pub(super) fn at_offset(file: &str, offset: usize, msg: impl Display) -> Error {
    Error::invalid_cloud(file, format!("byte offset {offset}: {msg}")).with("offset", offset)
}

/// Adds the `expected`/`found` details every reader reports.
pub(super) trait ExpectedFound {
    fn expected_found(self, expected: impl Display, found: impl Display) -> Self;
}

impl ExpectedFound for Error {
    fn expected_found(self, expected: impl Display, found: impl Display) -> Self {
        self.with("expected", expected.to_string()).with("found", found.to_string())
    }
}

/// Refuses a declared point count over the limit before anything is allocated for it.
pub(super) fn check_declared(file: &str, declared: u64, max_points: usize) -> Result<usize> {
    match usize::try_from(declared) {
        Ok(n) if n <= max_points => Ok(n),
        _ => Err(Error::new(
            ErrorCode::PayloadTooLarge,
            format!("{file}: header declares {declared} points, over the limit of {max_points}"),
        )
        .with("file", file)
        .with("points", declared)
        .with("limit", max_points)),
    }
}

/// A capacity to reserve for `declared` records when each takes at least `min_record` bytes of
/// the `available` ones: never more than the bytes can hold, whatever the header says.
pub(super) fn safe_capacity(declared: usize, available: usize, min_record: usize) -> usize {
    declared.min(available / min_record.max(1))
}

/// Text lines with 1-based numbers, a trailing `\r` removed.
pub(super) fn numbered_lines(text: &str, first: usize) -> impl Iterator<Item = (usize, &str)> {
    text.split('\n').enumerate().map(move |(i, l)| (i + first, l.strip_suffix('\r').unwrap_or(l)))
}

/// 1-based column of `token`, a sub-slice of `line`.
pub(super) fn column_of(line: &str, token: &str) -> usize {
    (token.as_ptr() as usize).saturating_sub(line.as_ptr() as usize) + 1
}

/// Decode bytes as UTF-8 text, or say at which line and byte offset they stop being text.
pub(super) fn as_text<'a>(file: &str, bytes: &'a [u8], first_line: usize, base: usize) -> Result<&'a str> {
    std::str::from_utf8(bytes).map_err(|e| {
        let bad = e.valid_up_to();
        let line = first_line + bytes.get(..bad).map_or(0, |b| b.iter().filter(|&&c| c == b'\n').count());
        at_line(file, line, format!("not text: invalid UTF-8 at byte offset {}", base + bad))
            .with("offset", base + bad)
            .expected_found("UTF-8 text", "binary data")
    })
}

/// Quote a token for a message, cut short so a huge garbage token cannot bloat the error.
pub(super) fn shown(token: &str) -> String {
    let mut s: String = token.chars().take(40).collect();
    if s.len() < token.len() {
        s.push('…');
    }
    format!("{s:?}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colour_rule_is_per_file() {
        assert_eq!(colors_from_numbers(&[[0.0, 0.5, 1.0]]), vec![[0, 128, 255]]);
        assert_eq!(colors_from_numbers(&[[0.0, 0.0, 1.0], [200.0, 0.0, 0.0]]), vec![[0, 0, 1], [200, 0, 0]]);
    }

    #[test]
    fn declared_counts_are_capped() {
        assert!(check_declared("a", 10, 10).is_ok());
        assert_eq!(check_declared("a", u64::MAX, 10).unwrap_err().code, ErrorCode::PayloadTooLarge);
        assert_eq!(safe_capacity(4_000_000_000, 20, 12), 1);
    }

    #[test]
    fn scalar_reads_both_endians() {
        assert_eq!(Scalar::U16.read(&[1, 2], false), Some(513.0));
        assert_eq!(Scalar::U16.read(&[1, 2], true), Some(258.0));
        assert_eq!(Scalar::F64.read(&[0; 7], false), None);
    }
}
