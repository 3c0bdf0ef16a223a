//! How much memory parsing an upload will take, read from its header alone.
//!
//! A server parses several uploads at once; what each needs is known before it is decoded (the
//! declared point counts, a PNG's size, a compressed PCD's inflated size), so it can reserve that
//! much of a shared budget first, or be refused. The same checks run again inside the parsers,
//! which never reserve more than these figures.

use super::{Format, ReadOptions, depth, detect_format, npy, pcd, ply, xyz};
use crate::error::Result;

/// Bytes a parsed point may take: position, normal and colour (27 bytes), once more for the
/// copy the non-finite filter makes, rounded up.
pub const PARSE_BYTES_PER_POINT: u64 = 64;

/// The most bytes parsing `bytes` as `name` may allocate, besides the bytes themselves. Declared
/// sizes over `opts.max_points` are refused here (413 `payload_too_large`), before anything is
/// decoded; a header too broken to read is left to the parser to report (0 bytes).
pub fn parse_footprint(name: &str, bytes: &[u8], opts: &ReadOptions) -> Result<u64> {
    let Ok(format) = detect_format(name, bytes) else { return Ok(0) };
    let max = opts.max_points;
    let (points, scratch) = match format {
        Format::Ply => (known(ply::holdable_points(name, bytes, max))?, 0),
        Format::Pcd => known(pcd::holdable_points(name, bytes, max))?,
        Format::Npy => (known(npy::holdable_points(name, bytes, max))?, 0),
        Format::Xyz => (xyz::max_rows(bytes).min(max), 0),
        Format::DepthPng => return depth_footprint(name, bytes, opts),
    };
    Ok(points as u64 * PARSE_BYTES_PER_POINT + scratch)
}

/// A depth PNG: its pixels decoded (2 bytes each), a point per pixel, and the colour image.
fn depth_footprint(name: &str, bytes: &[u8], opts: &ReadOptions) -> Result<u64> {
    let Ok((w, h)) = depth::depth_dimensions(name, bytes) else { return Ok(0) };
    let pixels = u64::from(w) * u64::from(h);
    depth::check_pixels(name, "depth image", (w, h), opts.max_points as u64, "limits.max_points")?;
    let color = match opts.color_image.as_deref() {
        Some(c) => color_footprint(name, c, opts.max_points)?,
        None => 0,
    };
    Ok(pixels * (2 + PARSE_BYTES_PER_POINT) + color)
}

/// A colour image decoded as RGBA then RGB (7 bytes a pixel), refused beyond
/// [`depth::COLOR_PIXELS_PER_POINT`] pixels per allowed point.
pub fn color_footprint(name: &str, bytes: &[u8], max_points: usize) -> Result<u64> {
    let Ok((w, h)) = depth::color_dimensions(name, bytes) else { return Ok(0) };
    let max = max_points as u64 * depth::COLOR_PIXELS_PER_POINT;
    depth::check_pixels(name, "colour image", (w, h), max, "limits.max_points x 4")?;
    Ok(u64::from(w) * u64::from(h) * 7)
}

/// A header error other than a refused size is the parser's to report, with its full detail.
fn known<T: Default>(r: Result<T>) -> Result<T> {
    match r {
        Err(e) if e.code == crate::error::ErrorCode::PayloadTooLarge => Err(e),
        other => Ok(other.unwrap_or_default()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::cloud::io::depth::tests::depth_png;
    use crate::cloud::io::parse_cloud;
    use crate::cloud::io::pcd::tests::binary_pcd;
    use crate::error::ErrorCode;

    fn opts(max_points: usize) -> ReadOptions {
        let k = Intrinsics { fx: 500.0, fy: 500.0, cx: 300.0, cy: 250.0, width: 0, height: 0 };
        ReadOptions { intrinsics: Some(k), max_points, ..Default::default() }
    }

    #[test]
    fn a_depth_image_is_refused_from_its_header_before_decoding() {
        let png = depth_png(600, 500, |_, _| 0);
        let e = parse_footprint("big.png", &png, &opts(1000)).unwrap_err();
        assert_eq!(e.code, ErrorCode::PayloadTooLarge);
        assert!(
            e.message.contains("600 x 500 = 300000 pixels") && e.message.contains("big.png"),
            "{}",
            e.message
        );
        assert_eq!((&e.details["pixels"], &e.details["limit"]), (&300000.into(), &1000.into()));
        // The parser applies the same rule itself (the CLI has no footprint step).
        let e = parse_cloud("big.png", &png, &opts(1000)).unwrap_err();
        assert_eq!((e.code, &e.details["width"]), (ErrorCode::PayloadTooLarge, &600.into()));
        // Within the limit: pixels decoded, a point each, at most.
        let f = parse_footprint("big.png", &png, &opts(300_000)).unwrap();
        assert_eq!(f, 300_000 * (2 + PARSE_BYTES_PER_POINT));
    }

    #[test]
    fn a_colour_image_may_have_four_pixels_a_point() {
        let mut jpg = std::io::Cursor::new(Vec::new());
        image::DynamicImage::new_rgb8(80, 50).write_to(&mut jpg, image::ImageFormat::Jpeg).unwrap();
        assert_eq!(color_footprint("c.jpg", jpg.get_ref(), 1000).unwrap(), 80 * 50 * 7);
        let e = color_footprint("c.jpg", jpg.get_ref(), 999).unwrap_err();
        assert_eq!((e.code, &e.details["limit"]), (ErrorCode::PayloadTooLarge, &3996.into()));
        let e = crate::cloud::io::decode_color_image("c.jpg", jpg.get_ref(), 3996).unwrap_err();
        assert_eq!(e.code, ErrorCode::PayloadTooLarge);
        let png = depth_png(4, 4, |_, _| 1000);
        let o = ReadOptions { color_image: Some(jpg.into_inner()), ..opts(999) };
        assert_eq!(parse_footprint("d.png", &png, &o).unwrap_err().details["limit"], 3996);
    }

    #[test]
    fn declared_counts_are_refused_and_counts_the_body_cannot_hold_are_not_reserved() {
        let head = |n: u64| {
            format!(
                "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
            )
        };
        let e = parse_footprint("v.ply", head(4_000_000_000).as_bytes(), &opts(300_000)).unwrap_err();
        assert_eq!(e.code, ErrorCode::PayloadTooLarge);
        // 300000 declared, one record present: one point's worth.
        let mut one = head(300_000).into_bytes();
        one.extend_from_slice(&[0; 12]);
        assert_eq!(parse_footprint("v.ply", &one, &opts(300_000)).unwrap(), PARSE_BYTES_PER_POINT);
        let npy = b"\x93NUMPY\x01\x00\x76\x00{'descr': '<f4', 'fortran_order': False, 'shape': (9000000000000, 3), }";
        let mut npy = npy.to_vec();
        npy.resize(10 + 0x76, b' ');
        let e = parse_footprint("a.npy", &npy, &opts(300_000)).unwrap_err();
        assert_eq!(e.code, ErrorCode::PayloadTooLarge);
        // Text: a row takes at least 6 bytes.
        assert_eq!(
            parse_footprint("a.xyz", b"1 2 3\n4 5 6\n", &opts(300_000)).unwrap(),
            3 * PARSE_BYTES_PER_POINT
        );
    }

    #[test]
    fn a_compressed_pcd_counts_what_it_inflates_to() {
        // 2 points of 8 fields, 34 bytes a point: 68 bytes inflated beside 2 points.
        let f = parse_footprint("a.pcd", &binary_pcd(true), &opts(10)).unwrap();
        assert_eq!(f, 2 * PARSE_BYTES_PER_POINT + 2 * 34);
        assert_eq!(
            parse_footprint("a.pcd", &binary_pcd(false), &opts(10)).unwrap(),
            2 * PARSE_BYTES_PER_POINT
        );
        assert_eq!(
            parse_footprint("a.pcd", &binary_pcd(true), &opts(1)).unwrap_err().code,
            ErrorCode::PayloadTooLarge
        );
    }

    #[test]
    fn a_header_too_broken_to_read_is_left_to_the_parser() {
        assert_eq!(parse_footprint("a.ply", b"ply\nformat nonsense\n", &opts(10)).unwrap(), 0);
        assert_eq!(parse_footprint("a.png", b"\x89PNG\r\n\x1a\nbroken", &opts(10)).unwrap(), 0);
    }
}
