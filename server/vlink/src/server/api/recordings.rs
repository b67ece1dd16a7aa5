//! Recordings: the frames a recovery used, as a bundle `vlink recover` reproduces off-line.

use super::common::S;
use crate::server::auth::Auth;
use crate::server::error::{ApiPath, AppError};
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};

/// A recording: a recovery bundle (the vision issue's format) of the frames the recovery saw,
/// with the calibration it used, so that `vlink recover` reproduces it off-line.
pub(super) fn write_recording(
    dir: &std::path::Path,
    (intrinsics, tag): (
        &vlink_engine::camera::Intrinsics,
        &crate::server::rig::TagSpec,
    ),
    frames: &[crate::server::cell::RecentFrame],
    handeye: &vlink_vision::bundle::HandEyeFile,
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
    handeye
        .write(&dir.join("handeye.json"))
        .map_err(|e| e.to_string())
}

#[utoipa::path(
    get,
    path = "/api/recordings/{id}",
    tag = "recovery",
    summary = "A recovery's frames and readings as a bundle (tar)",
    params(("id" = String, Path, description = "a recording id such as rec-1")),
    responses((status = 200, description = "the bundle", content_type = "application/x-tar", body = Vec<u8>), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn recording(
    State(state): S,
    _who: Auth,
    ApiPath(id): ApiPath<String>,
) -> Result<Response, AppError> {
    let valid = id
        .strip_prefix("rec-")
        .is_some_and(|n| !n.is_empty() && n.chars().all(|c| c.is_ascii_digit()));
    if !valid {
        return Err(AppError::bad_request(
            "bad_id",
            format!("'{id}' is not a recording id such as rec-1"),
        ));
    }
    let dir = state.config.data_dir.join("recordings").join(&id);
    if !dir.is_dir() {
        return Err(AppError::not_found(format!("no recording {id}")));
    }
    let tar = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, String> {
        let mut b = tar::Builder::new(Vec::new());
        b.append_dir_all(&id, &dir).map_err(|e| e.to_string())?;
        b.into_inner().map_err(|e| e.to_string())
    })
    .await?
    .map_err(AppError::internal)?;
    Ok(([(header::CONTENT_TYPE, "application/x-tar")], tar).into_response())
}
