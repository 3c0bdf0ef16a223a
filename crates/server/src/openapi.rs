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
    components(schemas(crate::options::RequestOptions)),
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

/// The document as pretty JSON (what `/openapi.json` serves).
pub fn document() -> String {
    ApiDoc::openapi().to_pretty_json().unwrap_or_else(|_| "{}".into())
}

#[cfg(test)]
mod tests {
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
