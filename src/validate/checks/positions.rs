//! V004: positions are finite and on the source map; lat/lon, altitude and heading plausible.

use super::need;
use crate::validate::{frame_label, Check, Context, Outcome};

pub struct PositionsOnMap;

impl Check for PositionsOnMap {
    fn code(&self) -> &'static str {
        "V004"
    }
    fn name(&self) -> &'static str {
        "positions"
    }
    fn run(&self, context: &Context) -> Outcome {
        let frames = need!(context.frames, "frames table");
        let manifest = need!(context.manifest, "manifest");
        let map = &manifest.source_map;
        let Some(pixel_from_map) = map.map_from_pixel.inverse() else {
            return Outcome::Fail(
                "manifest source_map.map_from_pixel is singular".into(),
                vec!["manifest.json: source_map.map_from_pixel".into()],
            );
        };
        let (w, h) = (map.width_px as f64, map.height_px as f64);
        let offenders: Vec<String> = frames
            .iter()
            .filter_map(|f| {
                let p = f.position;
                let problem = if !p.is_finite() {
                    Some(format!("position ({}, {}) is not finite", p.x_m, p.y_m))
                } else if !(f.lat_lon.lat_deg.is_finite() && f.lat_lon.lon_deg.is_finite())
                    || f.lat_lon.lat_deg.abs() > 90.0
                    || f.lat_lon.lon_deg.abs() > 180.0
                {
                    Some(format!("lat/lon ({}, {}) out of range", f.lat_lon.lat_deg, f.lat_lon.lon_deg))
                } else if !(f.altitude_m.is_finite() && f.altitude_m > 0.0) {
                    Some(format!("altitude {} m", f.altitude_m))
                } else if !(f.heading_deg.is_finite() && f.heading_deg > -180.0 - 1e-9 && f.heading_deg <= 180.0 + 1e-9)
                {
                    Some(format!("heading {} deg outside (-180, 180]", f.heading_deg))
                } else {
                    let (c, r) = pixel_from_map.apply(p.x_m, p.y_m);
                    (!(c >= 0.0 && r >= 0.0 && c <= w && r <= h))
                        .then(|| format!("position ({:.1}, {:.1}) m is off the map", p.x_m, p.y_m))
                };
                problem.map(|m| format!("{}: {m}", frame_label(f)))
            })
            .collect();
        crate::validate::conclude(
            offenders,
            format!("{} positions on the map", frames.len()),
            "frame(s) with bad positions",
        )
    }
}
