use super::*;
use crate::error::ErrorCode;

const MAX: usize = 1_000_000;

/// 64 grid points with normals and colours, written by Open3D 0.20 as binary_compressed: a real
/// LZF stream with back references, which `lzf_literals` below never produces.
pub(crate) const OPEN3D_COMPRESSED: &[u8] =
    include_bytes!("../../../../../tests/fixtures/io/grid64_open3d_compressed.pcd");

/// LZF stream of literal runs only: valid input for the decoder, no compressor needed.
pub(crate) fn lzf_literals(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    for chunk in data.chunks(32) {
        out.push(chunk.len() as u8 - 1);
        out.extend_from_slice(chunk);
    }
    out
}

pub(crate) fn binary_pcd(compressed: bool) -> Vec<u8> {
    let mut f = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb normal_x normal_y normal_z h\n\
         SIZE 4 4 4 4 4 4 4 2\nTYPE F F F U F F F U\nCOUNT 1 1 1 1 1 1 1 3\nWIDTH 2\nHEIGHT 1\n\
         VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA {}\n",
        if compressed { "binary_compressed" } else { "binary" }
    )
    .into_bytes();
    let pts = [
        ([1.0f32, 2.0, 3.0], 0x00FF8001u32, [0.0f32, 0.0, 1.0]),
        ([4.0, 5.0, 6.0], 0x00010203, [1.0, 0.0, 0.0]),
    ];
    let mut fields: Vec<Vec<u8>> = vec![Vec::new(); 8];
    for (p, rgb, n) in pts {
        for (a, v) in p.iter().enumerate() {
            fields[a].extend_from_slice(&v.to_le_bytes());
        }
        fields[3].extend_from_slice(&rgb.to_le_bytes());
        for (a, v) in n.iter().enumerate() {
            fields[4 + a].extend_from_slice(&v.to_le_bytes());
        }
        fields[7].extend_from_slice(&[9; 6]);
    }
    if compressed {
        let soa: Vec<u8> = fields.concat();
        let packed = lzf_literals(&soa);
        f.extend_from_slice(&(packed.len() as u32).to_le_bytes());
        f.extend_from_slice(&(soa.len() as u32).to_le_bytes());
        f.extend_from_slice(&packed);
    } else {
        let sizes = [4, 4, 4, 4, 4, 4, 4, 6];
        for k in 0..2 {
            for (field, size) in fields.iter().zip(sizes) {
                f.extend_from_slice(&field[k * size..(k + 1) * size]);
            }
        }
    }
    f
}

#[test]
fn ascii_with_packed_float_rgb() {
    let rgb = f32::from_bits(0x00FF0010);
    let f = format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\n\
         POINTS 2\nDATA ascii\n1 2 3 {rgb:e}\nnan nan nan 0\n"
    );
    let c = parse("a.pcd", f.as_bytes(), MAX).unwrap();
    assert_eq!(c.points[0], [1.0, 2.0, 3.0]);
    assert!(c.points[1][0].is_nan());
    assert_eq!(c.colors.unwrap()[0], [255, 0, 16]);
}

#[test]
fn binary_and_compressed_agree() {
    for compressed in [false, true] {
        let c = parse("a.pcd", &binary_pcd(compressed), MAX).unwrap();
        assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], "{compressed}");
        assert_eq!(c.normals.unwrap(), vec![[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]);
        assert_eq!(c.colors.unwrap(), vec![[255, 128, 1], [1, 2, 3]]);
    }
}

#[test]
fn lzf_back_references() {
    // "abc" literal, then a back reference of length 6 at distance 3: "abcabcabc".
    assert_eq!(lzf_decompress(&[2, b'a', b'b', b'c', 0x80, 2], 9).unwrap(), b"abcabcabc");
    assert!(lzf_decompress(&[0x80, 2], 4).is_err());
    assert!(lzf_decompress(&[2, b'a'], 3).is_err());
    assert!(lzf_decompress(&[0, b'a'], 2).is_err());
}

#[test]
fn compressed_size_lies_are_refused() {
    let mut f = binary_pcd(true);
    let at = f.windows(18).position(|w| w == b"binary_compressed\n").unwrap() + 18;
    f[at + 4..at + 8].copy_from_slice(&u32::MAX.to_le_bytes());
    let e = parse("a.pcd", &f, MAX).unwrap_err();
    assert!(e.message.contains("uncompressed size"), "{}", e.message);
}

#[test]
fn truncated_binary_counts_points() {
    let mut f = binary_pcd(false);
    f.truncate(f.len() - 3);
    let e = parse("a.pcd", &f, MAX).unwrap_err();
    assert!(e.message.contains("after 1 of 2 points"), "{}", e.message);
    assert_eq!(e.details["offset"], f.len());
}

#[test]
fn header_checks() {
    let base = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 2\nPOINTS 4\nDATA ascii\n";
    let f = base.replace("POINTS 4", "POINTS 3");
    let e = parse("a.pcd", f.as_bytes(), MAX).unwrap_err();
    assert!(e.message.contains("WIDTH*HEIGHT = 2*2 does not match POINTS 3"), "{}", e.message);
    let f = base.replace("FIELDS x y z", "FIELDS x y w");
    let e = parse("a.pcd", f.as_bytes(), MAX).unwrap_err();
    assert!(e.message.contains("no \"z\""), "{}", e.message);
    let f = base.replace("SIZE 4 4 4", "SIZE 4 4");
    let e = parse("a.pcd", f.as_bytes(), MAX).unwrap_err();
    assert!(e.message.contains("line 1") && e.message.contains("2 SIZE entries"), "{}", e.message);
    let f = base.replace("TYPE F F F", "TYPE F F X");
    let e = parse("a.pcd", f.as_bytes(), MAX).unwrap_err();
    assert!(e.message.contains("unsupported TYPE X"), "{}", e.message);
    let e = parse("a.pcd", base.as_bytes(), 3).unwrap_err();
    assert_eq!(e.code, ErrorCode::PayloadTooLarge);
    let e = parse("a.pcd", b"VERSION 0.7\nFIELDS x y z\n", MAX).unwrap_err();
    assert!(e.message.contains("no DATA line"), "{}", e.message);
}

#[test]
fn ascii_errors_locate_the_value() {
    let base = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nPOINTS 2\nDATA ascii\n";
    let e = parse("a.pcd", format!("{base}1 2 3\n1 2\n").as_bytes(), MAX).unwrap_err();
    assert!(
        e.message.contains("line 8") && e.message.contains("expected 3 values, found 2"),
        "{}",
        e.message
    );
    let e = parse("a.pcd", format!("{base}1 2 3\n1 2 q\n").as_bytes(), MAX).unwrap_err();
    assert!(e.message.contains("line 8, column 5"), "{}", e.message);
    let e = parse("a.pcd", format!("{base}1 2 3\n").as_bytes(), MAX).unwrap_err();
    assert!(e.message.contains("after 1 of 2 points"), "{}", e.message);
}

#[test]
fn reads_open3d_binary_compressed() {
    let c = parse("grid.pcd", OPEN3D_COMPRESSED, MAX).unwrap();
    assert_eq!(c.points.len(), 64);
    for (i, (p, rgb)) in c.points.iter().zip(c.colors.as_ref().unwrap()).enumerate() {
        let expected = [(i % 4) as f32 * 0.1, ((i / 4) % 4) as f32 * 0.1, (i / 16) as f32 * 0.1];
        assert!((0..3).all(|a| (p[a] - expected[a]).abs() < 1e-6), "{i}: {p:?}");
        assert_eq!(*rgb, [i as u8 * 4, 255 - i as u8 * 4, 128]);
    }
    assert!(c.normals.unwrap().iter().all(|n| *n == [0.0, 0.0, 1.0]));
}

#[test]
fn a_viewpoint_other_than_the_origin_is_the_stated_sensor() {
    let pcd = |vp: &str| {
        format!(
            "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n\
             VIEWPOINT {vp}\nPOINTS 1\nDATA ascii\n1 2 3\n"
        )
    };
    let c = parse("a.pcd", pcd("0.5 -1 2 0.7071068 0 0.7071068 0").as_bytes(), MAX).unwrap();
    assert_eq!(c.viewpoint, Some([0.5, -1.0, 2.0]));
    // PCL's default (and a rotation alone) says the sensor is at the origin: nothing stated.
    assert_eq!(parse("a.pcd", pcd("0 0 0 1 0 0 0").as_bytes(), MAX).unwrap().viewpoint, None);
    assert_eq!(parse("a.pcd", pcd("0 0 0 0 1 0 0").as_bytes(), MAX).unwrap().viewpoint, None);
    for bad in ["1 2 3", "1 2 3 1 0 0 0 9", "1 nan 3 1 0 0 0", "a b c d e f g"] {
        let e = parse("a.pcd", pcd(bad).as_bytes(), MAX).unwrap_err();
        assert_eq!(e.code, ErrorCode::InvalidPointCloud, "{bad}");
        assert!(e.message.contains("VIEWPOINT") && e.message.contains("line 9"), "{bad}: {}", e.message);
    }
}
