//! How a request is kept in the shared store: a JSON header (options, names, load reports,
//! cameras, sizes) followed by raw bytes. An uploaded cloud is kept as the file that was
//! uploaded and how it was read (a Kinect depth PNG is ~0.5 MB against ~3 MB of points), and a
//! worker parses it again exactly as the upload was; a cloud without its file (the CLI, tests)
//! is kept as little-endian arrays. The worker then plans the job again: the plan is a pure
//! function of the request and the settings, so every replica decides alike.

use crate::camera::Intrinsics;
use crate::cloud::PointCloud;
use crate::cloud::io::{LoadReport, ReadOptions};
use crate::error::{Error, Result};
use crate::registrar::Plan;
use crate::request::{CloudInput, Request, RequestOptions};
use serde::{Deserialize, Serialize};

const MAGIC: &[u8; 8] = b"GPCRREQ1";

#[derive(Serialize, Deserialize)]
struct CloudHeader {
    name: String,
    load: LoadReport,
    camera: Option<Intrinsics>,
    points: usize,
    normals: bool,
    colors: bool,
    /// The file's stated sensor position (absent in requests stored by older versions).
    #[serde(default)]
    viewpoint: Option<[f32; 3]>,
    /// Kept as its uploaded file instead of the arrays.
    upload: Option<UploadHeader>,
}

/// An uploaded file and its reading options; the file and the colour image follow as bytes.
#[derive(Serialize, Deserialize)]
struct UploadHeader {
    file_name: String,
    bytes: usize,
    intrinsics: Option<Intrinsics>,
    depth_scale: f64,
    depth_trunc: Option<f64>,
    max_points: usize,
    color_bytes: Option<usize>,
}

#[derive(Serialize, Deserialize)]
struct Header {
    options: RequestOptions,
    source: CloudHeader,
    target: CloudHeader,
    /// Each colour image: its size when kept raw, or taken from its cloud's upload.
    source_image: Option<ImageHeader>,
    target_image: Option<ImageHeader>,
}

#[derive(Serialize, Deserialize)]
enum ImageHeader {
    Raw(u32, u32),
    /// The same bytes as the cloud upload's colour image, decoded again.
    FromUpload,
}

fn header_of(c: &CloudInput) -> CloudHeader {
    CloudHeader {
        name: c.name.clone(),
        load: c.load.clone(),
        camera: c.cloud.camera,
        points: c.cloud.points.len(),
        normals: c.cloud.normals.is_some(),
        colors: c.cloud.colors.is_some(),
        viewpoint: c.cloud.viewpoint,
        upload: c.upload.as_ref().map(|u| UploadHeader {
            file_name: u.file_name.clone(),
            bytes: u.bytes.len(),
            intrinsics: u.read.intrinsics,
            depth_scale: u.read.depth_scale,
            depth_trunc: u.read.depth_trunc,
            max_points: u.read.max_points,
            color_bytes: u.read.color_image.as_ref().map(Vec::len),
        }),
    }
}

/// Whether a decoded colour image can be made again from its cloud's upload.
fn image_header(c: &CloudInput, image: &Option<image::RgbImage>) -> Option<ImageHeader> {
    let image = image.as_ref()?;
    let from_upload = c.upload.as_ref().is_some_and(|u| u.read.color_image.is_some());
    Some(if from_upload { ImageHeader::FromUpload } else { ImageHeader::Raw(image.width(), image.height()) })
}

fn put_vec3(out: &mut Vec<u8>, v: &[[f32; 3]]) {
    out.reserve(v.len() * 12);
    for p in v {
        for x in p {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
}

/// The request a plan was made from, as bytes.
pub fn encode(plan: &Plan) -> Vec<u8> {
    encode_parts([&plan.source, &plan.target], [&plan.source_image, &plan.target_image], &plan.options)
}

fn encode_parts(
    clouds: [&CloudInput; 2],
    images: [&Option<image::RgbImage>; 2],
    options: &RequestOptions,
) -> Vec<u8> {
    let header = Header {
        options: options.clone(),
        source: header_of(clouds[0]),
        target: header_of(clouds[1]),
        source_image: image_header(clouds[0], images[0]),
        target_image: image_header(clouds[1], images[1]),
    };
    let json = serde_json::to_vec(&header).unwrap_or_default();
    let points = clouds[0].cloud.points.len() + clouds[1].cloud.points.len();
    let mut out = Vec::with_capacity(16 + json.len() + 27 * points);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    for c in clouds {
        if let Some(u) = &c.upload {
            out.extend_from_slice(&u.bytes);
            if let Some(colour) = &u.read.color_image {
                out.extend_from_slice(colour);
            }
            continue;
        }
        let c = &c.cloud;
        put_vec3(&mut out, &c.points);
        if let Some(n) = &c.normals {
            put_vec3(&mut out, n);
        }
        if let Some(col) = &c.colors {
            out.extend(col.iter().flatten());
        }
    }
    for (c, img) in clouds.into_iter().zip(images) {
        if let Some(ImageHeader::Raw(..)) = image_header(c, img)
            && let Some(img) = img
        {
            out.extend_from_slice(img.as_raw());
        }
    }
    out
}

/// Reads the arrays after the header, checking every length.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

fn corrupt(what: &str) -> Error {
    Error::internal(format!(
        "the stored request is corrupt ({what}); was it written by another gpcr version?"
    ))
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len()).ok_or_else(|| corrupt(what))?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn vec3(&mut self, n: usize, what: &str) -> Result<Vec<[f32; 3]>> {
        let raw = self.take(n.checked_mul(12).ok_or_else(|| corrupt(what))?, what)?;
        Ok(raw
            .chunks_exact(12)
            .map(|c| {
                let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
                [f(0), f(4), f(8)]
            })
            .collect())
    }

    /// The cloud, parsed again from its upload or read from its arrays; the upload's colour
    /// image bytes, when it had one.
    fn cloud_input(&mut self, h: &CloudHeader) -> Result<(CloudInput, Option<Vec<u8>>)> {
        let Some(u) = &h.upload else {
            let cloud = self.cloud(h)?;
            return Ok((
                CloudInput { name: h.name.clone(), load: h.load.clone(), cloud, upload: None },
                None,
            ));
        };
        let bytes = self.take(u.bytes, "upload")?.to_vec();
        let colour = u.color_bytes.map(|n| self.take(n, "colour upload").map(<[u8]>::to_vec)).transpose()?;
        let read = ReadOptions {
            intrinsics: u.intrinsics,
            depth_scale: u.depth_scale,
            depth_trunc: u.depth_trunc,
            color_image: colour.clone(),
            max_points: u.max_points,
        };
        let (cloud, load) = crate::cloud::io::parse_cloud(&u.file_name, &bytes, &read)?;
        Ok((CloudInput { name: h.name.clone(), load, cloud, upload: None }, colour))
    }

    fn cloud(&mut self, h: &CloudHeader) -> Result<PointCloud> {
        let points = self.vec3(h.points, "points")?;
        let normals = if h.normals { Some(self.vec3(h.points, "normals")?) } else { None };
        let colors = if h.colors {
            let raw = self.take(h.points.checked_mul(3).ok_or_else(|| corrupt("colours"))?, "colours")?;
            Some(raw.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
        } else {
            None
        };
        Ok(PointCloud { points, normals, colors, camera: h.camera, viewpoint: h.viewpoint })
    }

    fn image(
        &mut self,
        h: &Option<ImageHeader>,
        upload_colour: Option<&[u8]>,
    ) -> Result<Option<image::RgbImage>> {
        match h {
            None => Ok(None),
            Some(ImageHeader::FromUpload) => {
                let bytes = upload_colour.ok_or_else(|| corrupt("colour image of the upload"))?;
                let img = image::load_from_memory(bytes).map_err(|e| corrupt(&e.to_string()))?;
                Ok(Some(img.to_rgb8()))
            }
            Some(ImageHeader::Raw(w, h)) => {
                let raw = self.take(*w as usize * *h as usize * 3, "colour image")?;
                image::RgbImage::from_raw(*w, *h, raw.to_vec())
                    .map(Some)
                    .ok_or_else(|| corrupt("colour image"))
            }
        }
    }
}

/// The request back from its bytes.
pub fn decode(bytes: &[u8]) -> Result<Request> {
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        return Err(corrupt("no header"));
    }
    let len = u64::from_le_bytes(bytes[8..16].try_into().map_err(|_| corrupt("header length"))?) as usize;
    let mut r = Reader { bytes, at: 16 };
    let header: Header =
        serde_json::from_slice(r.take(len, "header")?).map_err(|e| corrupt(&e.to_string()))?;
    let (source, source_colour) = r.cloud_input(&header.source)?;
    let (target, target_colour) = r.cloud_input(&header.target)?;
    let source_image = r.image(&header.source_image, source_colour.as_deref())?;
    let target_image = r.image(&header.target_image, target_colour.as_deref())?;
    if r.at != bytes.len() {
        return Err(corrupt("trailing bytes"));
    }
    Ok(Request { source, target, source_image, target_image, options: header.options })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::SanitizeReport;
    use crate::cloud::io::Format;

    fn input(name: &str, n: usize, colour: bool) -> CloudInput {
        let points: Vec<[f32; 3]> = (0..n).map(|i| [i as f32, -(i as f32) * 0.5, 1e-3 * i as f32]).collect();
        CloudInput {
            name: name.into(),
            load: LoadReport {
                format: Format::Ply,
                has_normals: true,
                has_colors: colour,
                sanitize: SanitizeReport::default(),
            },
            cloud: PointCloud {
                normals: Some(points.iter().map(|p| [p[1], p[0], 1.0]).collect()),
                colors: colour.then(|| (0..n).map(|i| [i as u8, 7, 200]).collect()),
                camera: Some(Intrinsics {
                    fx: 525.0,
                    fy: 525.0,
                    cx: 319.5,
                    cy: 239.5,
                    width: 640,
                    height: 480,
                }),
                // A PCD's stated sensor travels with the arrays.
                viewpoint: Some([0.5, -1.0, 2.0]),
                points,
            },
            upload: None,
        }
    }

    fn bytes_of(r: &Request) -> Vec<u8> {
        encode_parts([&r.source, &r.target], [&r.source_image, &r.target_image], &r.options)
    }

    #[test]
    fn a_request_survives_the_round_trip_bit_for_bit() {
        let options =
            RequestOptions { voxel: Some(0.05), seed: Some(7), steps: Some(3), ..Default::default() };
        let r = Request {
            source: input("a.ply", 1000, true),
            target: input("b.ply", 17, false),
            source_image: Some(image::RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8, y as u8, 9]))),
            target_image: None,
            options,
        };
        let back = decode(&bytes_of(&r)).unwrap();
        assert_eq!(back.source.cloud.points, r.source.cloud.points);
        assert_eq!(back.source.cloud.normals, r.source.cloud.normals);
        assert_eq!(back.source.cloud.colors, r.source.cloud.colors);
        assert_eq!(back.target.cloud.colors, None);
        assert_eq!(back.source.cloud.camera, r.source.cloud.camera);
        assert_eq!(back.source.cloud.viewpoint, Some([0.5, -1.0, 2.0]));
        assert_eq!(back.source_image, r.source_image);
        assert_eq!((back.source.name.as_str(), back.target.name.as_str()), ("a.ply", "b.ply"));
        assert_eq!(
            (back.options.voxel, back.options.seed, back.options.steps),
            (Some(0.05), Some(7), Some(3))
        );
    }

    #[test]
    fn an_uploaded_file_is_kept_as_uploaded_and_parsed_again_alike() {
        let xyz = b"0 0 1\n1 0 1\n0 1 2\n".to_vec();
        let read = ReadOptions { max_points: 10, ..Default::default() };
        let (cloud, load) = crate::cloud::io::parse_cloud("a.xyz", &xyz, &read).unwrap();
        let upload = Some(std::sync::Arc::new(crate::request::Upload {
            file_name: "a.xyz".into(),
            bytes: xyz.clone(),
            read,
        }));
        let uploaded = CloudInput { name: "source (a.xyz)".into(), cloud, load, upload };
        let r = Request {
            source: uploaded.clone(),
            target: input("b.ply", 5, false),
            source_image: None,
            target_image: None,
            options: RequestOptions::default(),
        };
        let bytes = bytes_of(&r);
        assert!(bytes.windows(xyz.len()).any(|w| w == xyz.as_slice()), "the file itself is kept");
        let back = decode(&bytes).unwrap();
        assert_eq!(back.source.cloud.points, uploaded.cloud.points);
        assert_eq!(back.source.name, "source (a.xyz)");
        assert_eq!(back.target.cloud.points, r.target.cloud.points);
    }

    #[test]
    fn truncated_bytes_are_an_error_not_a_panic() {
        let r = Request {
            source: input("a.ply", 10, true),
            target: input("b.ply", 10, true),
            source_image: None,
            target_image: None,
            options: RequestOptions::default(),
        };
        let bytes = bytes_of(&r);
        for cut in [0, 5, 16, 40, bytes.len() - 1] {
            assert!(decode(&bytes[..cut]).is_err(), "cut at {cut}");
        }
    }
}
