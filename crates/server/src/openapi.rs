//! The OpenAPI document, generated from the handlers' annotations. `openapi/openapi.json` is
//! this output; a test fails when the two drift (`GPCR_WRITE_OPENAPI=1 cargo test` rewrites it).

use super::routes::{batches, registrations, system};
use utoipa::OpenApi;

#[derive(OpenApi)]
#[openapi(
    info(title = "gpcr", description = "Generative point cloud registration: upload two point clouds, get the rigid transform, its support and pictures."),
    paths(
        registrations::submit, registrations::get, registrations::cancel, registrations::events,
        registrations::image, registrations::aligned_ply,
        batches::submit, batches::get,
        system::healthz, system::readyz, system::models, system::metrics, system::openapi,
    ),
    components(schemas(crate::options::UploadOptions)),
    modifiers(&BearerAuth),
    tags(
        (name = "registrations", description = "One pair at a time"),
        (name = "batches", description = "Many pairs in one upload"),
        (name = "system", description = "Health, readiness, models, metrics"),
    )
)]
pub struct ApiDoc;

struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// The document as pretty JSON (what `/openapi.json` serves without a token).
pub fn document() -> String {
    ApiDoc::openapi().to_pretty_json().unwrap_or_else(|_| "{}".into())
}

/// What `/openapi.json` serves: with `server.auth_token` set, every operation but `/healthz`
/// requires the bearer token, and the document says so.
pub fn served_document(secured: bool) -> String {
    let mut doc = ApiDoc::openapi();
    if secured {
        use utoipa::openapi::security::SecurityRequirement;
        let bearer = SecurityRequirement::new("bearer", Vec::<String>::new());
        for (path, item) in doc.paths.paths.iter_mut() {
            let open = path == "/healthz";
            for op in [&mut item.get, &mut item.post, &mut item.delete].into_iter().flatten() {
                op.security =
                    Some(if open { vec![SecurityRequirement::default()] } else { vec![bearer.clone()] });
            }
        }
    }
    doc.to_pretty_json().unwrap_or_else(|_| "{}".into())
}

#[cfg(test)]
mod tests {
    use serde_json::Value;

    fn oas_31_schema() -> Value {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../tests/fixtures/openapi/oas-3.1-schema-2022-10-07.json"
        );
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    /// What client generators need beyond the schema: unique operation ids.
    fn operation_ids(doc: &Value) -> Vec<String> {
        let mut ids = Vec::new();
        for item in doc["paths"].as_object().unwrap().values() {
            for op in item.as_object().unwrap().values() {
                ids.push(op["operationId"].as_str().expect("every operation has an id").to_string());
            }
        }
        ids
    }

    #[test]
    fn the_document_is_valid_openapi_31_with_unique_operation_ids() {
        let validator = jsonschema::validator_for(&oas_31_schema()).unwrap();
        for secured in [false, true] {
            let doc: Value = serde_json::from_str(&super::served_document(secured)).unwrap();
            let errors: Vec<String> =
                validator.iter_errors(&doc).map(|e| format!("{}: {e}", e.instance_path)).collect();
            assert!(errors.is_empty(), "secured {secured}: {} errors:\n{}", errors.len(), errors.join("\n"));
            let mut ids = operation_ids(&doc);
            let n = ids.len();
            ids.sort();
            ids.dedup();
            assert_eq!(ids.len(), n, "operation ids repeat: {ids:?}");
        }
        // The schema check bites: a response without its description is refused.
        let mut broken: Value = serde_json::from_str(&super::document()).unwrap();
        broken["paths"]["/healthz"]["get"]["responses"]["200"].as_object_mut().unwrap().remove("description");
        assert!(!validator.is_valid(&broken));
    }

    #[test]
    fn every_request_and_response_body_has_an_example() {
        let doc: Value = serde_json::from_str(&super::document()).unwrap();
        let schemas = &doc["components"]["schemas"];
        let mut missing = Vec::new();
        for (path, item) in doc["paths"].as_object().unwrap() {
            for (method, op) in item.as_object().unwrap() {
                let mut bodies: Vec<&Value> = op["responses"].as_object().unwrap().values().collect();
                bodies.push(&op["requestBody"]);
                for content in bodies.iter().filter_map(|b| b["content"].as_object()) {
                    for (kind, media) in content {
                        let Some(name) = media["schema"]["$ref"].as_str() else { continue };
                        let name = name.trim_start_matches("#/components/schemas/");
                        if schemas[name]["examples"].as_array().is_none_or(|e| e.is_empty()) {
                            missing.push(format!("{method} {path} {kind}: {name}"));
                        }
                    }
                }
            }
        }
        assert!(missing.is_empty(), "bodies without an example: {missing:?}");
    }

    #[test]
    fn error_codes_are_an_enum_and_a_token_is_declared() {
        let doc: Value = serde_json::from_str(&super::document()).unwrap();
        let code = &doc["components"]["schemas"]["ErrorDetail"]["properties"]["code"];
        let listed: Vec<&str> =
            code["enum"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        let table: Vec<&str> = crate::error::ErrorCode::ALL.iter().map(|c| c.as_str()).collect();
        assert_eq!(listed, table);
        assert!(doc["paths"]["/v1/models"]["get"].get("security").is_none(), "no token, no requirement");
        let secured: Value = serde_json::from_str(&super::served_document(true)).unwrap();
        assert_eq!(secured["paths"]["/v1/models"]["get"]["security"], serde_json::json!([{"bearer": []}]));
        assert_eq!(secured["paths"]["/healthz"]["get"]["security"], serde_json::json!([{}]));
        assert_eq!(secured["components"]["securitySchemes"]["bearer"]["scheme"], "bearer");
    }

    #[test]
    fn committed_spec_matches_the_code() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../openapi/openapi.json");
        let now = super::document();
        if std::env::var_os("GPCR_WRITE_OPENAPI").is_some() {
            std::fs::write(path, format!("{now}\n")).unwrap();
        }
        let committed = std::fs::read_to_string(path).unwrap_or_default();
        assert_eq!(
            committed.trim_end(),
            now.trim_end(),
            "openapi/openapi.json is out of date: run `GPCR_WRITE_OPENAPI=1 cargo test --lib openapi` and commit it"
        );
    }
}
