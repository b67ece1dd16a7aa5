//! Recordings: the frames a recovery used, as a bundle `vlink recover` reproduces off-line, and
//! the same as an MCAP recording (Foxglove's schemas; docs/RECORDINGS.md).

use super::common::S;
use crate::server::auth::Auth;
use crate::server::error::{ApiPath, AppError};
use axum::extract::{Query, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};

/// The MCAP file inside a recording's directory (left out of the bundle's tar).
pub use crate::server::foxglove::recorder::MCAP_NAME;

/// A recording: a recovery bundle (the vision issue's format) of the frames the recovery saw,
/// with the calibration it used, so that `vlink recover` reproduces it off-line; and the same
/// as MCAP ([`MCAP_NAME`]).
pub(super) fn write_recording(
    dir: &std::path::Path,
    (intrinsics, tag): (
        &vlink_engine::camera::Intrinsics,
        &crate::server::rig::TagSpec,
    ),
    frames: &[crate::server::cell::RecentFrame],
    handeye: &vlink_vision::bundle::HandEyeFile,
    robot: &vlink_engine::Robot,
) -> Result<(), String> {
    let tag = vlink_vision::bundle::TagSpec {
        family: tag.family.clone(),
        id: tag.id,
        size_m: tag.size_m,
        cube: Vec::new(),
    };
    let mut w = vlink_vision::bundle::BundleWriter::create(dir, intrinsics, &tag)
        .map_err(|e| e.to_string())?;
    for (image, q_deg, t) in frames {
        w.push(image, *t, *q_deg).map_err(|e| e.to_string())?;
    }
    drop(w);
    handeye
        .write(&dir.join("handeye.json"))
        .map_err(|e| e.to_string())?;
    let bundle = vlink_vision::bundle::Bundle::read(dir).map_err(|e| e.to_string())?;
    vlink_vision::recording::write_mcap(&bundle, Some(handeye), robot, &dir.join(MCAP_NAME))
        .map(|_| ())
        .map_err(|e| e.to_string())
}

#[utoipa::path(
    get,
    path = "/api/recordings",
    tag = "recovery",
    summary = "The recordings kept, newest first: each recovery's (bundle and MCAP) and each execution's (MCAP)",
    responses((status = 200, description = "{recordings: [{id, kind, bytes, created_unix, formats, execution?}], max_bytes}", body = Object), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn list_recordings(
    State(state): S,
    _who: Auth,
) -> Result<axum::Json<serde_json::Value>, AppError> {
    let st = state.clone();
    let list = tokio::task::spawn_blocking(move || st.foxglove.recorder.list()).await?;
    Ok(axum::Json(serde_json::json!({
        "recordings": list,
        "max_bytes": state.foxglove.recorder.max_bytes,
    })))
}

/// `GET /api/recordings/{id}`'s query.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingQuery {
    /// "bundle" (a tar, the default) or "mcap".
    pub format: Option<String>,
}

#[utoipa::path(
    get,
    path = "/api/recordings/{id}",
    tag = "recovery",
    summary = "A recovery's frames and readings as a bundle (tar) or as MCAP (?format=mcap, or Accept: application/x-mcap)",
    params(("id" = String, Path, description = "a recording id such as rec-1"), ("format" = Option<String>, Query, description = "bundle (default) or mcap")),
    responses((status = 200, description = "the bundle (application/x-tar) or the MCAP recording (application/x-mcap)", content((Vec<u8> = "application/x-tar"), (Vec<u8> = "application/x-mcap"))), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn recording(
    State(state): S,
    _who: Auth,
    ApiPath(id): ApiPath<String>,
    query: Result<Query<RecordingQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
) -> Result<Response, AppError> {
    let query = query.map_err(|e| AppError::bad_request("bad_query", e.body_text()))?;
    let accept_mcap = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|a| a.contains("application/x-mcap"));
    let mcap = match query.format.as_deref() {
        Some("mcap") => true,
        Some("bundle") => false,
        Some(other) => {
            return Err(AppError::bad_request(
                "bad_format",
                format!("format '{other}': bundle or mcap"),
            ))
        }
        None => accept_mcap,
    };
    if !crate::server::foxglove::recorder::valid_id(&id) {
        return Err(AppError::bad_request(
            "bad_id",
            format!("'{id}' is not a recording id such as rec-1 (a recovery's) or plan-3 (an execution's)"),
        ));
    }
    let dir = state.foxglove.recorder.dir.join(&id);
    if !dir.is_dir() {
        return Err(AppError::not_found(format!(
            "no recording {id} (GET /api/recordings lists them; past --recordings-max-mb the oldest are removed)"
        )));
    }
    // An execution's recording is MCAP only.
    let execution = !id.starts_with("rec-");
    if execution && query.format.as_deref() == Some("bundle") {
        return Err(AppError::not_found(format!(
            "{id} is an execution's recording: it is MCAP only (format=mcap); bundles are a recovery's (rec-N)"
        )));
    }
    let mcap = mcap || execution;
    if mcap {
        let path = dir.join(MCAP_NAME);
        let bytes = match tokio::fs::read(&path).await {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(AppError::not_found(format!(
                    "{id} has no MCAP recording (it was made before vlink wrote them): export its bundle with vlink export"
                )))
            }
            Err(e) => return Err(AppError::internal(e.to_string())),
        };
        return Ok((
            [
                (header::CONTENT_TYPE, "application/x-mcap".to_string()),
                (
                    header::CONTENT_DISPOSITION,
                    format!("attachment; filename=\"{id}.mcap\""),
                ),
            ],
            bytes,
        )
            .into_response());
    }
    let tar = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, String> {
        let mut b = tar::Builder::new(Vec::new());
        append_bundle(&mut b, &dir, std::path::Path::new(&id)).map_err(|e| e.to_string())?;
        b.into_inner().map_err(|e| e.to_string())
    })
    .await?
    .map_err(AppError::internal)?;
    Ok(([(header::CONTENT_TYPE, "application/x-tar")], tar).into_response())
}

/// The bundle's files under `name` in the tar: everything in `dir` but the MCAP copy.
fn append_bundle(
    b: &mut tar::Builder<Vec<u8>>,
    dir: &std::path::Path,
    name: &std::path::Path,
) -> std::io::Result<()> {
    b.append_dir(name, dir)?;
    let mut entries: Vec<_> = std::fs::read_dir(dir)?.collect::<Result<_, _>>()?;
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let path = e.path();
        let inside = name.join(e.file_name());
        if e.file_type()?.is_dir() {
            append_bundle(b, &path, &inside)?;
        } else if e.file_name() != MCAP_NAME {
            b.append_path_with_name(&path, &inside)?;
        }
    }
    Ok(())
}
