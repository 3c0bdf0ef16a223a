//! 16-bit depth PNG back-projection, with optional per-pixel colour from a PNG/JPEG image.
//!
//! A colour image of another size is sampled nearest-neighbour at the depth pixel's centre:
//! blending (bilinear) would mix foreground and background colours along depth edges, and the
//! 7-Scenes colour and depth cameras are not registered to sub-pixel accuracy anyway.

use super::common::ExpectedFound;
use crate::camera::Intrinsics;
use crate::cloud::PointCloud;
use crate::error::{Error, ErrorCode, Result};
use image::codecs::png::PngDecoder;
use image::{ColorType, DynamicImage, ImageDecoder, ImageReader, Limits};
use std::io::Cursor;

/// Decoders may not reserve more than this: a PNG header can claim any size.
const MAX_DECODE_BYTES: u64 = 256 << 20;

fn limits() -> Limits {
    let mut l = Limits::default();
    l.max_alloc = Some(MAX_DECODE_BYTES);
    l
}

fn color_name(c: ColorType) -> String {
    let bits = c.bytes_per_pixel() as u16 * 8 / c.channel_count() as u16;
    let kind = match c.channel_count() {
        1 => "grey",
        2 => "grey+alpha",
        3 => "RGB",
        _ => "RGBA",
    };
    format!("{bits}-bit {kind} ({c:?})")
}

pub(super) fn parse(
    file: &str,
    bytes: &[u8],
    intrinsics: Option<Intrinsics>,
    scale: f64,
    trunc: Option<f64>,
    color: Option<&[u8]>,
    max_points: usize,
) -> Result<PointCloud> {
    let decode_err = |e: image::ImageError| {
        Error::invalid_cloud(file, format!("cannot decode depth PNG: {e}"))
            .expected_found("a 16-bit grey PNG", e)
    };
    let mut decoder = PngDecoder::new(Cursor::new(bytes)).map_err(decode_err)?;
    decoder.set_limits(limits()).map_err(decode_err)?;
    let found = decoder.color_type();
    if found != ColorType::L16 {
        let what = color_name(found);
        return Err(Error::invalid_cloud(
            file,
            format!("depth PNG must be 16-bit greyscale (depth units), found {what}; an 8-bit or colour image holds no usable depth"),
        )
        .expected_found("16-bit grey (L16)", what));
    }
    let Some(k) = intrinsics else {
        return Err(Error::new(
            ErrorCode::InvalidArgument,
            format!("{file}: a depth image needs camera intrinsics: pass --intrinsics fx,fy,cx,cy"),
        )
        .with("file", file)
        .with("field", "intrinsics"));
    };
    k.validate("intrinsics")?;
    if !(scale.is_finite() && scale > 0.0) {
        return Err(Error::invalid_argument(
            "depth_scale",
            scale,
            "must be a positive number (units per metre)",
        ));
    }
    if let Some(t) = trunc.filter(|t| t.is_nan() || *t <= 0.0) {
        return Err(Error::invalid_argument("depth_trunc", t, "must be a positive number of metres"));
    }
    let (w, h) = decoder.dimensions();
    let depth = DynamicImage::from_decoder(decoder).map_err(decode_err)?.into_luma16();
    let rgb = match color {
        Some(c) => Some(decode_color(file, c)?),
        None => None,
    };
    let keep = |d: u16| {
        let z = f64::from(d) / scale;
        (d != 0 && trunc.is_none_or(|t| z <= t)).then_some(z)
    };
    // Depth points are always finite, so the limit can be applied before allocating.
    let valid = depth.pixels().filter(|p| keep(p.0[0]).is_some()).count();
    if valid > max_points {
        return Err(Error::new(
            ErrorCode::PayloadTooLarge,
            format!("{file}: {valid} valid depth pixels exceed the limit of {max_points} points"),
        )
        .with("file", file)
        .with("points", valid)
        .with("limit", max_points));
    }
    let mut points = Vec::with_capacity(valid);
    let mut colors = rgb.as_ref().map(|_| Vec::with_capacity(valid));
    for (u, v, p) in depth.enumerate_pixels() {
        let Some(z) = keep(p.0[0]) else { continue };
        points.push(k.unproject(f64::from(u), f64::from(v), z));
        if let (Some(img), Some(out)) = (rgb.as_ref(), colors.as_mut()) {
            let (cw, ch) = img.dimensions();
            let cu = nearest(u, w, cw);
            let cv = nearest(v, h, ch);
            out.push(img.get_pixel_checked(cu, cv).map_or([0; 3], |px| px.0));
        }
    }
    Ok(PointCloud { points, normals: None, colors, camera: Some(k.with_size(w, h)) })
}

/// The source index whose pixel covers the centre of target pixel `i` (of `n`) in a row of `m`.
fn nearest(i: u32, n: u32, m: u32) -> u32 {
    if n == m || n == 0 {
        return i;
    }
    let x = ((f64::from(i) + 0.5) * f64::from(m) / f64::from(n)).floor() as u32;
    x.min(m.saturating_sub(1))
}

fn decode_color(file: &str, bytes: &[u8]) -> Result<image::RgbImage> {
    let err = |e: String| {
        Error::invalid_cloud(file, format!("cannot decode the colour image: {e}"))
            .with("part", "color_image")
            .expected_found("a PNG or JPEG colour image", e)
    };
    let mut reader =
        ImageReader::new(Cursor::new(bytes)).with_guessed_format().map_err(|e| err(e.to_string()))?;
    reader.limits(limits());
    Ok(reader.decode().map_err(|e| err(e.to_string()))?.into_rgb8())
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use image::{ImageBuffer, Luma, Rgb};

    pub(crate) fn depth_png(w: u32, h: u32, f: impl Fn(u32, u32) -> u16) -> Vec<u8> {
        let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(w, h, |u, v| Luma([f(u, v)]));
        let mut out = Cursor::new(Vec::new());
        DynamicImage::ImageLuma16(img).write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    fn k() -> Option<Intrinsics> {
        Some(Intrinsics { fx: 2.0, fy: 2.0, cx: 1.0, cy: 1.0, width: 0, height: 0 })
    }

    #[test]
    fn back_projects_valid_pixels() {
        let png = depth_png(3, 2, |u, v| if u == 0 && v == 0 { 0 } else { 1000 * (u as u16 + 1) });
        let c = parse("d.png", &png, k(), 1000.0, Some(2.5), None, 100).unwrap();
        // (0,0) is invalid and the u = 2 column (3 m) is truncated.
        assert_eq!(c.points.len(), 3);
        assert_eq!(c.points[0], [0.0, -1.0, 2.0]);
        assert_eq!(c.camera.unwrap().width, 3);
        assert_eq!(c.camera.unwrap().height, 2);
    }

    #[test]
    fn colours_from_resized_image() {
        let png = depth_png(2, 2, |_, _| 1000);
        let img = ImageBuffer::from_fn(4, 4, |u, v| Rgb([u as u8 * 60, v as u8 * 60, 7]));
        let mut col = Cursor::new(Vec::new());
        DynamicImage::ImageRgb8(img).write_to(&mut col, image::ImageFormat::Jpeg).unwrap();
        let c = parse("d.png", &png, k(), 1000.0, None, Some(col.get_ref()), 100).unwrap();
        assert_eq!(c.colors.as_ref().unwrap().len(), 4);
        let e = parse("d.png", &png, k(), 1000.0, None, Some(b"not an image"), 100).unwrap_err();
        assert!(e.message.contains("colour image"), "{}", e.message);
    }

    #[test]
    fn needs_intrinsics_and_16_bits() {
        let png = depth_png(2, 2, |_, _| 1000);
        let e = parse("d.png", &png, None, 1000.0, None, None, 100).unwrap_err();
        assert_eq!(e.code, ErrorCode::InvalidArgument);
        assert!(e.message.contains("--intrinsics fx,fy,cx,cy"), "{}", e.message);
        let img = ImageBuffer::from_fn(2, 2, |_, _| Luma([7u8]));
        let mut png8 = Cursor::new(Vec::new());
        DynamicImage::ImageLuma8(img).write_to(&mut png8, image::ImageFormat::Png).unwrap();
        let e = parse("d.png", png8.get_ref(), k(), 1000.0, None, None, 100).unwrap_err();
        assert!(e.message.contains("16-bit") && e.message.contains("8-bit grey"), "{}", e.message);
        let e = parse("d.png", &png, k(), 1000.0, None, None, 3).unwrap_err();
        assert_eq!(e.code, ErrorCode::PayloadTooLarge);
    }
}
