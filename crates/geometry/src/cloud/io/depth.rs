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

/// Pixels a colour image may have for each point the limit allows: colour cameras often have
/// more pixels than their depth camera (1920 x 1080 beside a 512 x 424 depth image).
pub const COLOR_PIXELS_PER_POINT: u64 = 4;

/// Room for a decoder's own buffers beyond the decoded pixels (JPEG's MCU rows, PNG's zlib
/// window).
const DECODER_SLACK: u64 = 16 << 20;

/// An image's pixel count from its header, refused beyond `max_pixels` before anything is
/// decoded: zlib packs zeros about 1000:1, so a 1.8 MB PNG can declare 30000 x 30000 pixels.
pub(super) fn check_pixels(
    file: &str,
    what: &str,
    (w, h): (u32, u32),
    max_pixels: u64,
    limit: &str,
) -> Result<()> {
    let pixels = u64::from(w) * u64::from(h);
    if pixels <= max_pixels {
        return Ok(());
    }
    Err(Error::new(
        ErrorCode::PayloadTooLarge,
        format!("{file}: the {what} declares {w} x {h} = {pixels} pixels, over the limit of {max_pixels} ({limit})"),
    )
    .with("file", file)
    .with("width", w)
    .with("height", h)
    .with("pixels", pixels)
    .with("limit", max_pixels))
}

/// Decoder limits that let it allocate the declared image and its own buffers, no more.
fn limits_for(decoded_bytes: u64) -> Limits {
    let mut l = Limits::default();
    l.max_alloc = Some(decoded_bytes + DECODER_SLACK);
    l
}

/// A depth PNG's width and height from its header (nothing decoded).
pub(super) fn depth_dimensions(file: &str, bytes: &[u8]) -> Result<(u32, u32)> {
    let decoder = PngDecoder::new(Cursor::new(bytes)).map_err(|e| depth_decode_error(file, e))?;
    Ok(decoder.dimensions())
}

/// A colour image's width and height from its header (nothing decoded).
pub(super) fn color_dimensions(file: &str, bytes: &[u8]) -> Result<(u32, u32)> {
    ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| color_error(file, e.to_string()))?
        .into_dimensions()
        .map_err(|e| color_error(file, e.to_string()))
}

fn depth_decode_error(file: &str, e: image::ImageError) -> Error {
    Error::invalid_cloud(file, format!("cannot decode depth PNG: {e}")).expected_found("a 16-bit grey PNG", e)
}

fn color_error(file: &str, e: String) -> Error {
    Error::new(ErrorCode::UnsupportedFormat, format!("{file}: not a PNG/JPEG colour image: {e}"))
        .with("file", file)
        .expected_found("a PNG or JPEG colour image", e)
}

/// Decode a PNG/JPEG colour image of at most `max_pixels` pixels (its header is read first).
pub fn decode_color_image(file: &str, bytes: &[u8], max_pixels: u64) -> Result<image::RgbImage> {
    let (w, h) = color_dimensions(file, bytes)?;
    check_pixels(file, "colour image", (w, h), max_pixels, "limits.max_points x 4")?;
    let mut reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| color_error(file, e.to_string()))?;
    // RGBA is the widest layout a decoder produces before the conversion to RGB.
    reader.limits(limits_for(u64::from(w) * u64::from(h) * 4));
    Ok(reader.decode().map_err(|e| color_error(file, e.to_string()))?.into_rgb8())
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
    let decode_err = |e: image::ImageError| depth_decode_error(file, e);
    let mut decoder = PngDecoder::new(Cursor::new(bytes)).map_err(decode_err)?;
    let (w, h) = decoder.dimensions();
    // Each pixel can be a point: the header's size is the declared point count.
    check_pixels(file, "depth image", (w, h), max_points as u64, "limits.max_points")?;
    decoder.set_limits(limits_for(decoder.total_bytes())).map_err(decode_err)?;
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
    let depth = DynamicImage::from_decoder(decoder).map_err(decode_err)?.into_luma16();
    let rgb = match color {
        Some(c) => Some(decode_color_image(file, c, max_points as u64 * COLOR_PIXELS_PER_POINT)?),
        None => None,
    };
    let keep = |d: u16| {
        let z = f64::from(d) / scale;
        (d != 0 && trunc.is_none_or(|t| z <= t)).then_some(z)
    };
    let valid = depth.pixels().filter(|p| keep(p.0[0]).is_some()).count();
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
    Ok(PointCloud { points, normals: None, colors, camera: Some(k.with_size(w, h)), viewpoint: None })
}

/// The source index whose pixel covers the centre of target pixel `i` (of `n`) in a row of `m`.
fn nearest(i: u32, n: u32, m: u32) -> u32 {
    if n == m || n == 0 {
        return i;
    }
    let x = ((f64::from(i) + 0.5) * f64::from(m) / f64::from(n)).floor() as u32;
    x.min(m.saturating_sub(1))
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
