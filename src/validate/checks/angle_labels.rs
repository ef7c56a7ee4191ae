//! V005: angle labels are unit vectors and agree with their angle in degrees.

use super::need;
use crate::validate::{frame_label, Check, Context, Outcome};

/// Tolerance on |(sin, cos)| - 1 and on the degree value.
const TOLERANCE: f64 = 1e-6;

pub struct AngleLabelsUnit;

impl Check for AngleLabelsUnit {
    fn code(&self) -> &'static str {
        "V005"
    }
    fn name(&self) -> &'static str {
        "angle-labels"
    }
    fn run(&self, context: &Context) -> Outcome {
        let frames = need!(context.frames, "frames table");
        let offenders: Vec<String> = frames
            .iter()
            .filter_map(|f| {
                let norm = f.angle_sin.hypot(f.angle_cos);
                if !(norm - 1.0).abs().le(&TOLERANCE) {
                    return Some(format!("{}: |(sin, cos)| = {norm}", frame_label(f)));
                }
                let from_vector = f.angle_sin.atan2(f.angle_cos).to_degrees();
                let gap = (from_vector - f.angle_deg + 540.0).rem_euclid(360.0) - 180.0;
                (!gap.abs().le(&TOLERANCE)).then(|| {
                    format!("{}: angle_deg {} but (sin, cos) gives {from_vector}", frame_label(f), f.angle_deg)
                })
            })
            .collect();
        crate::validate::conclude(
            offenders,
            format!("{} angle labels are unit vectors", frames.len()),
            "bad angle label(s)",
        )
    }
}
