//! What the console draws, in Foxglove's terms: the camera overlay as `foxglove.ImageAnnotations`
//! (the tags seen, the outline the calibration predicts, the measured pose's axes) and the plan
//! preview as `foxglove.SceneUpdate` (the three tool paths coloured as the paper's Fig. 6 and the
//! console's, and the ghost: the arm where the plan ends).

use crate::server::state::AppState;
use foxglove::messages::{
    line_primitive, points_annotation, scene_entity_deletion, Color, ImageAnnotations,
    LinePrimitive, Point2, Point3, PointsAnnotation, SceneEntity, SceneEntityDeletion, SceneUpdate,
    TextAnnotation,
};
use serde_json::Value;
use vlink_vision::recording as rec;

fn color(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

fn px(v: &Value) -> Option<Point2> {
    Some(Point2 {
        x: v.get(0)?.as_f64()?,
        y: v.get(1)?.as_f64()?,
    })
}

fn outline(points: Vec<Point2>, c: Option<Color>, thickness: f64, t: f64) -> PointsAnnotation {
    PointsAnnotation {
        timestamp: Some(rec::stamp(t)),
        r#type: points_annotation::Type::LineLoop as i32,
        points,
        outline_color: c,
        outline_colors: Vec::new(),
        fill_color: None,
        thickness,
        metadata: Vec::new(),
    }
}

/// The camera overlay (the JSON the console's `/ws/camera` sends with each frame) as image
/// annotations: each tag seen (green, its id beside it), the predicted outline (blue) and the
/// measured pose's axes (x red, y green, z blue).
pub fn annotations(overlay: &Value) -> ImageAnnotations {
    let t = overlay["t_unix"].as_f64().unwrap_or(0.0);
    let mut points = Vec::new();
    let mut texts = Vec::new();
    for tag in overlay["tags"].as_array().into_iter().flatten() {
        let corners: Vec<Point2> = tag["corners_px"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(px)
            .collect();
        if corners.len() == 4 {
            texts.push(TextAnnotation {
                timestamp: Some(rec::stamp(t)),
                position: Some(corners[0]),
                text: format!("tag {}", tag["id"]),
                font_size: 14.0,
                text_color: color(0.2, 0.9, 0.3, 1.0),
                background_color: color(0.0, 0.0, 0.0, 0.5),
                metadata: Vec::new(),
            });
            points.push(outline(corners, color(0.2, 0.9, 0.3, 1.0), 2.0, t));
        }
    }
    let predicted: Vec<Point2> = overlay["predicted_corners_px"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(px)
        .collect();
    if predicted.len() == 4 {
        points.push(outline(predicted, color(0.25, 0.55, 1.0, 1.0), 1.5, t));
    }
    let axes: Vec<Point2> = overlay["axes_px"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(px)
        .collect();
    if axes.len() == 4 {
        points.push(PointsAnnotation {
            timestamp: Some(rec::stamp(t)),
            r#type: points_annotation::Type::LineList as i32,
            points: vec![axes[0], axes[1], axes[0], axes[2], axes[0], axes[3]],
            outline_color: None,
            outline_colors: vec![
                Color {
                    r: 1.0,
                    g: 0.2,
                    b: 0.2,
                    a: 1.0,
                },
                Color {
                    r: 1.0,
                    g: 0.2,
                    b: 0.2,
                    a: 1.0,
                },
                Color {
                    r: 0.2,
                    g: 0.9,
                    b: 0.2,
                    a: 1.0,
                },
                Color {
                    r: 0.2,
                    g: 0.9,
                    b: 0.2,
                    a: 1.0,
                },
                Color {
                    r: 0.3,
                    g: 0.4,
                    b: 1.0,
                    a: 1.0,
                },
                Color {
                    r: 0.3,
                    g: 0.4,
                    b: 1.0,
                    a: 1.0,
                },
            ],
            fill_color: None,
            thickness: 2.0,
            metadata: Vec::new(),
        });
    }
    ImageAnnotations {
        timestamp: Some(rec::stamp(t)),
        circles: Vec::new(),
        points,
        texts,
        metadata: Vec::new(),
    }
}

/// The console's path colours (web/src/scene.js): healthy red, unadapted yellow, adapted blue.
const PATHS: [(&str, [f64; 3]); 3] = [
    ("healthy", [0.90, 0.22, 0.21]),
    ("unadapted", [0.98, 0.75, 0.18]),
    ("adapted", [0.16, 0.47, 0.95]),
];

fn line(points: Vec<Point3>, rgb: [f64; 3], alpha: f64, thickness: f64) -> LinePrimitive {
    LinePrimitive {
        r#type: line_primitive::Type::LineStrip as i32,
        pose: None,
        thickness,
        scale_invariant: true,
        points,
        color: color(rgb[0], rgb[1], rgb[2], alpha),
        colors: Vec::new(),
        indices: Vec::new(),
    }
}

fn p3(p: &nalgebra::Vector3<f64>) -> Point3 {
    Point3 {
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

/// A plan (its record's JSON and its last configuration, rad) as a scene: the three tool
/// paths and the ghost arm (its joint origins and tool, a line).
pub fn plan_scene(
    robot: &vlink_engine::Robot,
    id: &str,
    json: &Value,
    last_q: Option<&vlink_engine::robot::Joints>,
    t: f64,
) -> SceneUpdate {
    let mut lines = Vec::new();
    for (name, rgb) in PATHS {
        let pts: Vec<Point3> = json[name]["waypoints"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|w| {
                let p = w["tool_position_m"].as_array()?;
                Some(Point3 {
                    x: p.first()?.as_f64()?,
                    y: p.get(1)?.as_f64()?,
                    z: p.get(2)?.as_f64()?,
                })
            })
            .collect();
        if pts.len() >= 2 {
            lines.push(line(pts, rgb, 1.0, 3.0));
        }
    }
    if let Some(q) = last_q {
        let f = robot.frames(q);
        let mut pts = vec![Point3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        }];
        pts.extend(f.joints.iter().map(|j| p3(&j.translation.vector)));
        pts.push(p3(&f.tool.translation.vector));
        lines.push(line(pts, [0.7, 0.75, 0.8], 0.6, 8.0));
    }
    SceneUpdate {
        deletions: vec![SceneEntityDeletion {
            timestamp: Some(rec::stamp(t)),
            r#type: scene_entity_deletion::Type::All as i32,
            id: String::new(),
        }],
        entities: vec![SceneEntity {
            timestamp: Some(rec::stamp(t)),
            frame_id: rec::BASE_FRAME.into(),
            id: format!("plan/{id}"),
            lifetime: None,
            frame_locked: true,
            metadata: Vec::new(),
            arrows: Vec::new(),
            cubes: Vec::new(),
            spheres: Vec::new(),
            cylinders: Vec::new(),
            lines,
            triangles: Vec::new(),
            texts: Vec::new(),
            models: Vec::new(),
        }],
    }
}

/// Sends the current plan's scene when it changes, and again every second (a late subscriber
/// gets it); no plan: an empty scene. The workflow's lock is held only to read the current
/// plan's id, and to copy the plan when it changed (the e-stop takes that lock too).
#[derive(Default)]
pub struct ScenePublisher {
    shown: Option<Option<String>>,
    cached: Option<SceneUpdate>,
}

fn empty_scene(t: f64) -> SceneUpdate {
    SceneUpdate {
        deletions: vec![SceneEntityDeletion {
            timestamp: Some(rec::stamp(t)),
            r#type: scene_entity_deletion::Type::All as i32,
            id: String::new(),
        }],
        entities: Vec::new(),
    }
}

impl ScenePublisher {
    pub fn tick(&mut self, state: &AppState, repeat: bool) {
        let changed = {
            let Ok(w) = state.workflow.lock() else { return };
            let key = w.current_plan().map(str::to_string);
            if self.shown.as_ref() == Some(&key) {
                None
            } else {
                let plan = key.as_deref().and_then(|id| {
                    let p = w.plan(id)?;
                    Some((p.json.clone(), p.qs.last().copied()))
                });
                Some((key, plan))
            }
        };
        let t = crate::server::db::now_unix();
        match changed {
            Some((key, plan)) => {
                let update = match (&key, plan) {
                    (Some(id), Some((json, q))) => {
                        plan_scene(&state.robot, id, &json, q.as_ref(), t)
                    }
                    _ => empty_scene(t),
                };
                self.shown = Some(key);
                state.foxglove.channels.plan.log(&update);
                self.cached = Some(update);
            }
            None if repeat => {
                if let Some(u) = &self.cached {
                    state.foxglove.channels.plan.log(u);
                }
            }
            None => {}
        }
    }
}
