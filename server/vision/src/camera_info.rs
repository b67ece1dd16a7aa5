//! Intrinsics as ROS `camera_info` YAML (the format `camera_calibration` writes).

use crate::error::VisionError;
use serde::{Deserialize, Serialize};
use vlink_engine::camera::Intrinsics;

#[derive(Debug, Serialize, Deserialize)]
struct MatrixYaml {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

#[derive(Debug, Serialize, Deserialize)]
struct CameraInfoYaml {
    image_width: u32,
    image_height: u32,
    #[serde(default)]
    camera_name: Option<String>,
    camera_matrix: MatrixYaml,
    distortion_model: String,
    distortion_coefficients: MatrixYaml,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rectification_matrix: Option<MatrixYaml>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    projection_matrix: Option<MatrixYaml>,
}

/// Parses camera_info YAML text; `path` names the source in errors.
pub fn parse(text: &str, path: &str) -> Result<Intrinsics, VisionError> {
    let bad = |detail: String| VisionError::Format {
        path: path.to_string(),
        detail,
    };
    let y: CameraInfoYaml =
        serde_norway::from_str(text).map_err(|e| bad(format!("not camera_info YAML: {e}")))?;
    if y.camera_matrix.rows != 3 || y.camera_matrix.cols != 3 || y.camera_matrix.data.len() != 9 {
        return Err(bad("camera_matrix must be 3 x 3 with 9 values".into()));
    }
    if y.distortion_model != "plumb_bob" && y.distortion_model != "rational_polynomial" {
        return Err(bad(format!(
            "distortion_model '{}' is not supported (plumb_bob)",
            y.distortion_model
        )));
    }
    let d = &y.distortion_coefficients.data;
    if d.len() < 4 {
        return Err(bad(format!(
            "distortion_coefficients has {} values; plumb_bob needs 5",
            d.len()
        )));
    }
    let m = &y.camera_matrix.data;
    let k = Intrinsics {
        width: y.image_width,
        height: y.image_height,
        fx: m[0],
        fy: m[4],
        cx: m[2],
        cy: m[5],
        dist: [d[0], d[1], d[2], d[3], d.get(4).copied().unwrap_or(0.0)],
    };
    if !k.is_valid() {
        return Err(bad(
            "intrinsics must be finite with positive focal lengths and image size".into(),
        ));
    }
    Ok(k)
}

/// Reads a camera_info YAML file.
pub fn read(path: &std::path::Path) -> Result<Intrinsics, VisionError> {
    let p = path.to_string_lossy().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| VisionError::Io {
        path: p.clone(),
        detail: e.to_string(),
    })?;
    parse(&text, &p)
}

/// camera_info YAML for `k`.
pub fn to_yaml(k: &Intrinsics, camera_name: &str) -> String {
    let y = CameraInfoYaml {
        image_width: k.width,
        image_height: k.height,
        camera_name: Some(camera_name.to_string()),
        camera_matrix: MatrixYaml {
            rows: 3,
            cols: 3,
            data: vec![k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        },
        distortion_model: "plumb_bob".into(),
        distortion_coefficients: MatrixYaml {
            rows: 1,
            cols: 5,
            data: k.dist.to_vec(),
        },
        rectification_matrix: Some(MatrixYaml {
            rows: 3,
            cols: 3,
            data: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        }),
        projection_matrix: Some(MatrixYaml {
            rows: 3,
            cols: 4,
            data: vec![
                k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
        }),
    };
    serde_norway::to_string(&y).unwrap_or_default()
}

/// Writes camera_info YAML.
pub fn write(path: &std::path::Path, k: &Intrinsics, camera_name: &str) -> Result<(), VisionError> {
    std::fs::write(path, to_yaml(k, camera_name)).map_err(|e| VisionError::Io {
        path: path.to_string_lossy().into(),
        detail: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let k = Intrinsics {
            width: 640,
            height: 480,
            fx: 601.5,
            fy: 599.25,
            cx: 321.0,
            cy: 238.5,
            dist: [0.05, -0.1, 0.001, 0.002, 0.01],
        };
        let back = parse(&to_yaml(&k, "cam"), "x").expect("round trip");
        assert_eq!(back, k);
        assert!(parse("image_width: 1", "x")
            .unwrap_err()
            .to_string()
            .contains("not camera_info YAML"));
        let nan = to_yaml(&k, "cam").replace("601.5", ".nan");
        assert!(parse(&nan, "x").unwrap_err().to_string().contains("finite"));
    }
}
