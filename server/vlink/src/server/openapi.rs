//! The OpenAPI document, generated from the handlers' own annotations (`#[utoipa::path]` next
//! to each handler, the request bodies' types): what a client or a fuzzer reads at
//! `/api/openapi.json`.

use super::error::ErrorBody;
use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::OpenApi;

#[derive(OpenApi)]
#[openapi(
    info(title = "vlink console API", description = "The operator console's server: the recovery workflow from fault to verified execution (docs/API.md)."),
    paths(
        super::api::health,
        super::api::get_state,
        super::api::login,
        super::api::whoami,
        super::api::logout,
        super::api::stage_fault,
        super::api::reset_sim,
        super::api::sim_camera,
        super::api::clear_fault,
        super::api::confirm_joint,
        super::api::hand_eye,
        super::api::faults::report_fault,
        super::api::calibration_run::plan_calibration_run,
        super::api::look::plan_look_motion,
        super::api::run_recovery,
        super::api::get_recovery,
        super::api::accept_recovery,
        super::api::recording,
        super::api::recordings::list_recordings,
        super::api::create_plan,
        super::api::get_plan,
        super::api::approve,
        super::api::withdraw,
        super::api::execute,
        super::api::release_estop,
        super::api::estop,
        super::api::audit_log,
        super::api::robot_urdf,
        super::api::scenarios,
        super::api::sweep,
        openapi_json,
        super::ws::state_ws,
        super::ws::camera_ws,
    ),
    components(schemas(ErrorBody)),
    modifiers(&Security)
)]
struct Doc;

/// The security schemes: the bearer token, the session cookie, and (WebSockets only) the
/// token as a query parameter.
struct Security;

impl utoipa::Modify for Security {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let c = openapi.components.get_or_insert_with(Default::default);
        c.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
        c.add_security_scheme(
            "cookie",
            SecurityScheme::ApiKey(ApiKey::Cookie(ApiKeyValue::new(super::auth::COOKIE))),
        );
        c.add_security_scheme(
            "token",
            SecurityScheme::ApiKey(ApiKey::Query(ApiKeyValue::new("token"))),
        );
    }
}

/// The document (built once).
pub fn document() -> utoipa::openapi::OpenApi {
    static DOC: std::sync::OnceLock<utoipa::openapi::OpenApi> = std::sync::OnceLock::new();
    DOC.get_or_init(|| {
        let mut d = Doc::openapi();
        d.info.version = env!("CARGO_PKG_VERSION").to_string();
        d
    })
    .clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_document_has_bodies_parameters_security_and_real_statuses() {
        let d = serde_json::to_value(document()).expect("json");
        let paths = d["paths"].as_object().expect("paths");
        assert!(paths.len() >= 24, "{}", paths.len());
        let plans = &d["paths"]["/api/plans"]["post"];
        assert!(plans["responses"]["201"].is_object(), "{plans}");
        assert!(plans["responses"].get("200").is_none(), "{plans}");
        assert!(
            plans["requestBody"]["content"]["application/json"]["schema"].is_object(),
            "{plans}"
        );
        let approve = &d["paths"]["/api/plans/{id}/approve"]["post"];
        assert_eq!(approve["parameters"][0]["name"], "id", "{approve}");
        assert_eq!(approve["parameters"][0]["in"], "path", "{approve}");
        let schemes = d["components"]["securitySchemes"]
            .as_object()
            .expect("schemes");
        for s in ["bearer", "cookie", "token"] {
            assert!(schemes.contains_key(s), "{s}");
        }
        // Every operation but the public ones says how it is authenticated.
        let public = ["/api/health", "/api/session", "/api/openapi.json"];
        for (path, ops) in paths {
            for (method, op) in ops.as_object().expect("ops") {
                if public.contains(&path.as_str())
                    && !(path == "/api/session" && method == "delete")
                {
                    continue;
                }
                assert!(op["security"].is_array(), "{method} {path} has no security");
            }
        }
        // A body-taking POST names its schema, with the fields that belong to it.
        let plan_body = &d["components"]["schemas"]["PlanBody"]["properties"];
        for f in ["task", "pick_m", "place_m", "target_m", "speed_scale"] {
            assert!(plan_body[f].is_object(), "PlanBody.{f}: {plan_body}");
        }
    }
}

#[utoipa::path(
    get,
    path = "/api/openapi.json",
    tag = "system",
    summary = "This document",
    responses((status = 200, description = "the OpenAPI document", body = Object), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
)]
pub async fn openapi_json() -> axum::Json<utoipa::openapi::OpenApi> {
    axum::Json(document())
}
