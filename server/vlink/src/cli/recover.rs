//! `vlink recover`: a broken joint's angle (or encoder offset) from a recovery bundle, or, when
//! the tag is not seen, a view that brings it back.

use super::args::{KindArg, RecoverArgs};
use super::failure::Failure;
use super::output;
use super::parse;
use super::vision::detector;
use serde::Serialize;
use vlink_engine::recover::propose_view;
use vlink_vision::bundle::{Bundle, HandEyeFile};
use vlink_vision::pipeline::{self, FaultKind};

#[derive(Serialize)]
struct RankOut {
    joint: usize,
    score: f64,
    angle_deg: f64,
}

#[derive(Serialize)]
struct HistoryOut {
    frames: usize,
    angle_deg: f64,
    ci95_deg: f64,
}

#[derive(Serialize)]
struct ProposalOut {
    q_deg: [f64; 6],
    visible_fraction: f64,
}

#[derive(Serialize)]
struct RecoverOut {
    status: &'static str,
    joint: Option<usize>,
    joints: Vec<usize>,
    kind: &'static str,
    angle_deg: Option<f64>,
    angles_deg: Vec<f64>,
    offset_deg: Option<f64>,
    ci95_deg: Option<f64>,
    frames_used: usize,
    frames_total: usize,
    rms_px: Option<f64>,
    ranking: Vec<RankOut>,
    virtual_link_mean_deg: Option<f64>,
    history: Vec<HistoryOut>,
    converged_at_frame: Option<usize>,
    detail: Option<String>,
    proposal: Option<ProposalOut>,
}

fn circular_mean(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let (s, c) = v
        .iter()
        .fold((0.0, 0.0), |(s, c), a| (s + a.sin(), c + a.cos()));
    Some(f64::atan2(s, c))
}

/// `vlink recover`.
pub(crate) fn recover(cmd: RecoverArgs) -> Result<(), Failure> {
    let robot = cmd.arm.robot()?;
    let joints = match &cmd.joint {
        Some(j) => parse::joint_list("--joint", j)?,
        None => Vec::new(),
    };
    if joints.len() > 2 {
        return Err("--joint: one or two joints".to_string().into());
    }
    let kind = match cmd.kind {
        KindArg::Locked => FaultKind::Locked,
        KindArg::EncoderOffset => FaultKind::EncoderOffset,
    };
    let opened = vlink_vision::recording::open(&cmd.bundle).map_err(|e| e.to_string())?;
    let dir = opened.dir.as_path();
    let bundle = Bundle::read(dir).map_err(|e| e.to_string())?;
    let he_path = match &cmd.handeye {
        Some(p) => p.clone(),
        None => [bundle.handeye_path(), dir.join("..").join("calibration").join("handeye.json")]
            .into_iter()
            .find(|p| p.is_file())
            .ok_or_else(|| format!("no handeye.json in {} or beside it: run vlink calibrate on a calibration bundle and pass --handeye", dir.display()))?,
    };
    let he = HandEyeFile::read(&he_path).map_err(|e| format!("--handeye: {e}"))?;
    let cell = pipeline::cell_from(&bundle, &he).map_err(|e| e.to_string())?;
    let det = detector(&bundle.tag.family)?;
    let observed = pipeline::observe_bundle(&bundle, &det, &cell.intrinsics, None)
        .map_err(|e| e.to_string())?;
    let kind_name = match kind {
        FaultKind::Locked => "locked",
        FaultKind::EncoderOffset => "encoder_offset",
    };
    let zero_based: Vec<usize> = joints.iter().map(|j| j - 1).collect();
    let mut out = RecoverOut {
        status: "ok",
        joint: None,
        joints: Vec::new(),
        kind: kind_name,
        angle_deg: None,
        angles_deg: Vec::new(),
        offset_deg: None,
        ci95_deg: None,
        frames_used: 0,
        frames_total: observed.len(),
        rms_px: None,
        ranking: Vec::new(),
        virtual_link_mean_deg: None,
        history: Vec::new(),
        converged_at_frame: None,
        detail: None,
        proposal: None,
    };
    match pipeline::recover(
        &robot,
        &cell,
        &observed,
        &zero_based,
        kind,
        0.05f64.to_radians(),
    ) {
        Ok(r) => {
            let one_based: Vec<usize> = r.joints.iter().map(|j| j + 1).collect();
            out.joint = one_based.first().copied();
            out.joints = one_based;
            match kind {
                FaultKind::Locked => {
                    out.angles_deg = r.fit.params.iter().map(|a| a.to_degrees()).collect();
                    out.angle_deg = out.angles_deg.first().copied();
                }
                FaultKind::EncoderOffset => out.offset_deg = Some(-r.fit.params[0].to_degrees()),
            }
            out.ci95_deg = r.fit.ci95.iter().map(|c| c.to_degrees()).reduce(f64::max);
            out.frames_used = r.fit.frames_used;
            out.rms_px = Some(r.fit.rms_px);
            out.ranking = r
                .ranking
                .iter()
                .map(|h| RankOut {
                    joint: h.joint + 1,
                    score: h.rms_px,
                    angle_deg: h.angle.to_degrees(),
                })
                .collect();
            out.virtual_link_mean_deg = circular_mean(&r.virtual_link).map(f64::to_degrees);
            out.history = r
                .history
                .iter()
                .map(|(n, a, c)| HistoryOut {
                    frames: *n,
                    angle_deg: a.to_degrees(),
                    ci95_deg: c.to_degrees(),
                })
                .collect();
            out.converged_at_frame = r.converged_at;
        }
        Err(e) => {
            out.status = "no_view";
            out.detail = Some(e.to_string());
            if let (Some(&j), Some(last)) = (zero_based.first(), observed.last()) {
                let range = robot.joints[j]
                    .limits
                    .unwrap_or((-std::f64::consts::PI, std::f64::consts::PI));
                out.proposal = propose_view(&robot, &cell, &last.q_reading, j, range, 1).map(|p| {
                    ProposalOut {
                        q_deg: p.q.map(f64::to_degrees),
                        visible_fraction: p.visible_fraction,
                    }
                });
            }
        }
    }
    output::emit(cmd.json, &out, |w| {
        if out.status != "ok" {
            writeln!(w, "no estimate: {}", out.detail.clone().unwrap_or_default())?;
            return match &out.proposal {
                Some(p) => writeln!(w, "move the healthy joints to {:?} deg: the tag is then in view for {:.0} % of the joint's possible angles", p.q_deg.map(|a| (a * 10.0).round() / 10.0), p.visible_fraction * 100.0),
                None if zero_based.is_empty() => writeln!(w, "name the broken joint with --joint for a proposal that brings the tag into view"),
                None => writeln!(w, "no motion of the healthy joints brings the tag into view"),
            };
        }
        match kind {
            FaultKind::Locked => writeln!(
                w,
                "joint {} {}: {} deg +- {:.4} deg (95 %), {} of {} frames, rms {:.3} px",
                out.joints
                    .iter()
                    .map(|j| j.to_string())
                    .collect::<Vec<_>>()
                    .join(" and "),
                kind_name,
                out.angles_deg
                    .iter()
                    .map(|a| format!("{a:.4}"))
                    .collect::<Vec<_>>()
                    .join(", "),
                out.ci95_deg.unwrap_or(f64::NAN),
                out.frames_used,
                out.frames_total,
                out.rms_px.unwrap_or(f64::NAN)
            )?,
            FaultKind::EncoderOffset => writeln!(
                w,
                "joint {} encoder reads {:.4} deg off (+- {:.4} deg, 95 %), {} of {} frames",
                out.joint.unwrap_or(0),
                out.offset_deg.unwrap_or(f64::NAN),
                out.ci95_deg.unwrap_or(f64::NAN),
                out.frames_used,
                out.frames_total
            )?,
        }
        if let Some(v) = out.virtual_link_mean_deg {
            writeln!(
                w,
                "the paper's per-frame eq. 6 (atan2), averaged: {v:.4} deg"
            )?;
        }
        writeln!(w, "ranking (rms px with that joint free):")?;
        for r in &out.ranking {
            writeln!(
                w,
                "  joint {}: {:.3} px (angle {:.2} deg)",
                r.joint, r.score, r.angle_deg
            )?;
        }
        Ok(())
    })
}
