//! The multipart bodies as the OpenAPI document describes them, for client generators: the
//! handlers read the parts by name (`upload.rs`); these types only carry the schema.

use utoipa::ToSchema;

/// `POST /v1/registrations`: one pair.
#[derive(ToSchema)]
#[schema(examples(json!({"source": "(frame-000100.depth.png bytes)", "target": "(frame-000150.depth.png bytes)", "options": "{\"intrinsics\": [585, 585, 320, 240], \"depth_scale\": 1000}"})))]
#[allow(dead_code)]
pub struct RegistrationUpload {
    /// The source cloud: PLY, PCD, XYZ/CSV/PTS, NPY or a 16-bit depth PNG (with `intrinsics`).
    #[schema(value_type = String, format = Binary)]
    pub source: Vec<u8>,
    /// The target cloud, in any of the same formats.
    #[schema(value_type = String, format = Binary)]
    pub target: Vec<u8>,
    /// A PNG/JPEG colour image of the source depth PNG (per-point colours, image features).
    #[schema(value_type = Option<String>, format = Binary)]
    pub source_color: Option<Vec<u8>>,
    /// The same for the target.
    #[schema(value_type = Option<String>, format = Binary)]
    pub target_color: Option<Vec<u8>>,
    /// `UploadOptions` as a JSON text part.
    #[schema(value_type = Option<String>, example = json!("{\"intrinsics\": [585, 585, 320, 240], \"depth_scale\": 1000}"))]
    pub options: Option<String>,
}

/// `POST /v1/batches`: pairs `source_K` / `target_K` for K = 0, 1, ... (optional
/// `source_color_K`, `target_color_K`, `options_K`), and one shared `options`.
#[derive(ToSchema)]
#[schema(examples(json!({"source_0": "(a.ply bytes)", "target_0": "(b.ply bytes)", "source_1": "(c.pcd bytes)", "target_1": "(d.pcd bytes)", "options": "{\"seed\": 1}"})))]
#[allow(dead_code)]
pub struct BatchUpload {
    /// The first pair's source cloud (the others follow as `source_1`, `source_2`, ...).
    #[schema(value_type = String, format = Binary)]
    pub source_0: Vec<u8>,
    /// The first pair's target cloud.
    #[schema(value_type = String, format = Binary)]
    pub target_0: Vec<u8>,
    /// `UploadOptions` shared by every pair without its own `options_K`, as JSON text.
    #[schema(value_type = Option<String>)]
    pub options: Option<String>,
}
