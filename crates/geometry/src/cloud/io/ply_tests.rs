use super::*;
use crate::error::ErrorCode;

const MAX: usize = 1_000_000;

fn header(format: &str, body: &str) -> Vec<u8> {
    format!("ply\nformat {format} 1.0\ncomment test\nobj_info none\n{body}end_header\n").into_bytes()
}

fn le(vals: &[f32]) -> Vec<u8> {
    vals.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[test]
fn ascii_with_normals_and_colours() {
    let f = header(
        "ascii",
        "element vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\n\
         property float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
         property float intensity\n",
    );
    let mut f = f;
    f.extend_from_slice(b"1 2 3 0 0 1 255 0 10 0.5\n\n4 5 6 1 0 0 1 2 3 9\n");
    let c = parse("a.ply", &f, MAX).unwrap();
    assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert_eq!(c.normals.unwrap(), vec![[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]);
    assert_eq!(c.colors.unwrap(), vec![[255, 0, 10], [1, 2, 3]]);
}

#[test]
fn binary_both_endians_with_faces_before_and_after() {
    for (fmt, big) in [("binary_little_endian", false), ("binary_big_endian", true)] {
        let mut f = header(
            fmt,
            "element face 2\nproperty list uchar int vertex_indices\nproperty uchar flag\n\
             element vertex 2\nproperty double x\nproperty float32 y\nproperty int16 z\n\
             property uint8 diffuse_red\nproperty uint8 diffuse_green\nproperty uint8 diffuse_blue\n\
             element edge 1\nproperty int vertex1\n",
        );
        let i32b = |v: i32| if big { v.to_be_bytes() } else { v.to_le_bytes() };
        // Faces: a triangle and a quad, each followed by the flag byte.
        f.push(3);
        for i in [0, 1, 2] {
            f.extend_from_slice(&i32b(i));
        }
        f.push(9);
        f.push(4);
        for i in [0, 1, 2, 3] {
            f.extend_from_slice(&i32b(i));
        }
        f.push(9);
        for (x, y, z) in [(1.5f64, 2.5f32, 3i16), (-1.0, -2.0, -3)] {
            f.extend_from_slice(&if big { x.to_be_bytes() } else { x.to_le_bytes() });
            f.extend_from_slice(&if big { y.to_be_bytes() } else { y.to_le_bytes() });
            f.extend_from_slice(&if big { z.to_be_bytes() } else { z.to_le_bytes() });
            f.extend_from_slice(&[10, 20, 30]);
        }
        f.extend_from_slice(&i32b(0));
        let c = parse("a.ply", &f, MAX).unwrap();
        assert_eq!(c.points, vec![[1.5, 2.5, 3.0], [-1.0, -2.0, -3.0]], "{fmt}");
        assert_eq!(c.colors.unwrap(), vec![[10, 20, 30]; 2]);
        assert!(c.normals.is_none());
    }
}

#[test]
fn vertex_with_a_list_property_reads_the_slow_path() {
    let mut f = header(
        "binary_little_endian",
        "element vertex 2\nproperty float x\nproperty list uchar float extra\nproperty float y\n\
         property float z\nproperty float red\nproperty float green\nproperty float blue\n",
    );
    f.extend_from_slice(&le(&[1.0]));
    f.push(2);
    f.extend_from_slice(&le(&[7.0, 7.0, 2.0, 3.0, 1.0, 0.5, 0.0]));
    f.extend_from_slice(&le(&[4.0]));
    f.push(0);
    f.extend_from_slice(&le(&[5.0, 6.0, 0.0, 0.0, 0.0]));
    let c = parse("a.ply", &f, MAX).unwrap();
    assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert_eq!(c.colors.unwrap(), vec![[255, 128, 0], [0, 0, 0]]);
}

#[test]
fn truncated_binary_body_counts_complete_vertices() {
    let mut f = header(
        "binary_little_endian",
        "element vertex 5\nproperty float x\nproperty float y\nproperty float z\n",
    );
    let start = f.len();
    f.extend_from_slice(&le(&[0.0; 3 * 3]));
    f.extend_from_slice(&[0; 5]);
    let e = parse("t.ply", &f, MAX).unwrap_err();
    assert_eq!(e.code, ErrorCode::InvalidPointCloud);
    assert!(e.message.starts_with("t.ply: "), "{}", e.message);
    assert!(e.message.contains("3 of 5 vertex records complete"), "{}", e.message);
    assert_eq!(e.details["offset"], start + 41);
    assert_eq!(e.details["complete"], 3);
    assert_eq!(e.details["element"], "vertex");
}

#[test]
fn ascii_count_larger_than_data() {
    let mut f = header("ascii", "element vertex 4\nproperty float x\nproperty float y\nproperty float z\n");
    f.extend_from_slice(b"1 2 3\n4 5 6\n");
    let e = parse("a.ply", &f, MAX).unwrap_err();
    assert!(e.message.contains("file ends after 2 of 4 vertex lines"), "{}", e.message);
    assert_eq!(e.details["line"], 11);
}

#[test]
fn ascii_extra_tokens_and_bad_numbers() {
    let mut f = header("ascii", "element vertex 2\nproperty float x\nproperty float y\nproperty float z\n");
    let mut g = f.clone();
    f.extend_from_slice(b"1 2 3\n4 5 6 7\n");
    let e = parse("a.ply", &f, MAX).unwrap_err();
    assert!(
        e.message.contains("line 11, column 7") && e.message.contains("expected 3 values, found 4"),
        "{}",
        e.message
    );
    assert_eq!(e.details["index"], 1);
    g.extend_from_slice(b"1 2 3\n4 x 6\n");
    let e = parse("a.ply", &g, MAX).unwrap_err();
    assert!(e.message.contains("column 3") && e.message.contains("\"y\" is \"x\""), "{}", e.message);
    assert_eq!(e.details["expected"], "a number");
}

#[test]
fn missing_axis_and_unsupported_type() {
    let f = header("ascii", "element vertex 1\nproperty float x\nproperty float z\n");
    let e = parse("a.ply", &f, MAX).unwrap_err();
    assert!(e.message.contains("line 5") && e.message.contains("\"y\" is missing"), "{}", e.message);
    assert_eq!(e.details["element"], "vertex");
    let f = header("ascii", "element vertex 1\nproperty float x\nproperty half y\n");
    let e = parse("a.ply", &f, MAX).unwrap_err();
    assert!(
        e.message.contains("line 7") && e.message.contains("unsupported property type \"half\""),
        "{}",
        e.message
    );
    assert_eq!(e.details["found"], "half");
}

#[test]
fn header_errors_name_the_line() {
    let e = parse("a.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n", MAX).unwrap_err();
    assert!(e.message.contains("no end_header"), "{}", e.message);
    let e = parse("a.ply", b"ply\nformat ascii 1.0\nelement vertex many\nend_header\n", MAX).unwrap_err();
    assert!(e.message.contains("line 3"), "{}", e.message);
    let e = parse("a.ply", b"ply\nelement vertex 0\nend_header\n", MAX).unwrap_err();
    assert!(e.message.contains("no format line"), "{}", e.message);
    let e = parse("a.ply", b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", MAX).unwrap_err();
    assert!(e.message.contains("no vertex element"), "{}", e.message);
    let e = parse("a.ply", b"plyx\nformat ascii 1.0\n", MAX).unwrap_err();
    assert_eq!(e.details["line"], 1);
}

#[test]
fn huge_declared_count_neither_allocates_nor_passes_the_limit() {
    let f = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n\
              property float y\nproperty float z\nend_header\n\0\0\0\0\0\0\0\0\0\0\0\0";
    let e = parse("big.ply", f, usize::MAX).unwrap_err();
    assert!(e.message.contains("1 of 4000000000 vertex records complete"), "{}", e.message);
    let e = parse("big.ply", f, 5_000_000).unwrap_err();
    assert_eq!(e.code, ErrorCode::PayloadTooLarge);
    // The same count in a face element before the vertex: skipped by size, not by a loop.
    let f = b"ply\nformat binary_little_endian 1.0\nelement face 18446744073709551615\nproperty list uchar int v\n\
              element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x03";
    let e = parse("big.ply", f, MAX).unwrap_err();
    assert!(e.message.contains("face"), "{}", e.message);
}

#[test]
fn zero_property_elements_are_skipped_in_constant_time() {
    let mut f = header(
        "binary_little_endian",
        "element empty 18446744073709551615\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n",
    );
    f.extend_from_slice(&le(&[1.0, 2.0, 3.0]));
    assert_eq!(parse("a.ply", &f, MAX).unwrap().points, vec![[1.0, 2.0, 3.0]]);
}

#[test]
fn crlf_header_is_accepted() {
    let mut f = b"ply\r\nformat ascii 1.0\r\nelement vertex 1\r\nproperty float x\r\nproperty float y\r\n\
                  property float z\r\nend_header\r\n"
        .to_vec();
    f.extend_from_slice(b"1 2 3\r\n");
    assert_eq!(parse("a.ply", &f, MAX).unwrap().points, vec![[1.0, 2.0, 3.0]]);
}
