//! Plots a person would rather look at: flown tracks over the orthophoto (arrived green,
//! failed red, ideal route black) per trial set, and each flight's distance from the ideal
//! route along the route, one panel per set.

use std::path::Path;

use font8x8::legacy::BASIC_LEGACY;
use image::{Rgb, RgbImage};

use super::{ReportError, RunResults};
use crate::dataset::preview::MapCanvas;
use crate::geo::{MapPoint, Orthophoto};
use crate::metrics::{Termination, CORRIDOR_M};

const ARRIVED: [u8; 3] = [40, 220, 60];
const FAILED: [u8; 3] = [235, 45, 45];
const IDEAL: [u8; 3] = [0, 0, 0];
const INK: [u8; 3] = [20, 20, 20];

/// Draws `text` with the 8x8 font at `scale`, top-left at (x, y), on a pale box.
pub fn text(
    image: &mut RgbImage,
    x: i64,
    y: i64,
    text: &str,
    scale: i64,
    colour: [u8; 3],
    background: Option<[u8; 3]>,
) {
    let width = 8 * scale * text.chars().count() as i64;
    if let Some(bg) = background {
        fill_rect(image, x - 2, y - 2, width + 4, 8 * scale + 4, bg);
    }
    for (i, c) in text.chars().enumerate() {
        let Some(glyph) = BASIC_LEGACY.get(c as usize) else { continue };
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    let (gx, gy) = (x + (i as i64 * 8 + col) * scale, y + row as i64 * scale);
                    fill_rect(image, gx, gy, scale, scale, colour);
                }
            }
        }
    }
}

fn fill_rect(image: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, colour: [u8; 3]) {
    for yy in y.max(0)..(y + h).min(image.height() as i64) {
        for xx in x.max(0)..(x + w).min(image.width() as i64) {
            image.put_pixel(xx as u32, yy as u32, Rgb(colour));
        }
    }
}

fn line(image: &mut RgbImage, a: (f64, f64), b: (f64, f64), colour: [u8; 3]) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
        fill_rect(image, x.round() as i64, y.round() as i64, 1, 1, colour);
    }
}

/// Writes a plot as PNG, compressed hard: plots are written once and looked at often.
fn save(image: &RgbImage, path: &Path) -> Result<(), ReportError> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let fail = |reason: String| ReportError::Plot { path: path.to_path_buf(), reason };
    let mut bytes = Vec::new();
    image
        .write_with_encoder(PngEncoder::new_with_quality(&mut bytes, CompressionType::Default, FilterType::Adaptive))
        .map_err(|e| fail(e.to_string()))?;
    std::fs::write(path, bytes).map_err(|e| fail(e.to_string()))
}

fn arrived(termination: &Termination) -> bool {
    matches!(termination, Termination::Arrived)
}

/// The flights of one set over the map.
///
/// # Errors
/// The PNG cannot be written.
pub fn tracks(results: &RunResults, map: &Orthophoto, set: &str, path: &Path) -> Result<(), ReportError> {
    let mut canvas = MapCanvas::muted(map);
    let flights: Vec<_> = results.flights.iter().filter(|f| f.set == set).collect();
    for route in &results.routes {
        if flights.iter().any(|f| f.route_id == route.route_id) {
            let plan: Vec<MapPoint> = route.plan.iter().map(|p| MapPoint::new(p[0], p[1])).collect();
            canvas.polyline(&plan, IDEAL, 3);
        }
    }
    // Failed flights first, so arrived ones stay visible where they overlap.
    for want_arrived in [false, true] {
        for flight in flights.iter().filter(|f| arrived(&f.termination) == want_arrived) {
            let colour = if want_arrived { ARRIVED } else { FAILED };
            canvas.polyline(&flight.positions(), colour, 1);
        }
    }
    for flight in &flights {
        canvas.dot(MapPoint::new(flight.end[0], flight.end[1]), [255, 255, 255], 3);
    }
    let done = flights.iter().filter(|f| arrived(&f.termination)).count();
    let title = format!("{} / {}: {done} of {} arrived", results.model, set, flights.len());
    text(&mut canvas.image, 6, 6, &title, 2, INK, Some([235, 235, 235]));
    save(&canvas.image, path)
}

const PANEL_W: i64 = 420;
const PANEL_H: i64 = 240;
const MARGIN_L: i64 = 56;
const MARGIN_B: i64 = 30;
const MARGIN_T: i64 = 26;

/// Distance from the ideal route against progress along it, one panel per set.
///
/// # Errors
/// The PNG cannot be written.
pub fn route_error(results: &RunResults, path: &Path) -> Result<(), ReportError> {
    let routes = results.polylines();
    let sets: Vec<&str> = results.scenario.sets.iter().map(|s| s.name.as_str()).collect();
    let columns = 3i64;
    let rows = (sets.len() as i64 + columns - 1) / columns;
    let mut image = RgbImage::from_pixel((PANEL_W * columns) as u32, (PANEL_H * rows.max(1)) as u32, Rgb([255; 3]));
    let x_max = routes.values().map(|r| r.length_m()).fold(1.0, f64::max);
    let y_max = 1.25 * CORRIDOR_M;
    for (index, set) in sets.iter().enumerate() {
        let (ox, oy) = ((index as i64 % columns) * PANEL_W, (index as i64 / columns) * PANEL_H);
        let (plot_w, plot_h) = ((PANEL_W - MARGIN_L - 12) as f64, (PANEL_H - MARGIN_T - MARGIN_B) as f64);
        let to_px = |along: f64, distance: f64| {
            (
                (ox + MARGIN_L) as f64 + plot_w * (along / x_max).clamp(0.0, 1.0),
                (oy + MARGIN_T) as f64 + plot_h * (1.0 - (distance / y_max).clamp(0.0, 1.0)),
            )
        };
        // Axes, the corridor, labels.
        line(&mut image, to_px(0.0, 0.0), to_px(x_max, 0.0), INK);
        line(&mut image, to_px(0.0, 0.0), to_px(0.0, y_max), INK);
        let mut x = 0.0;
        while x <= x_max {
            let (px, py) = to_px(x, 0.0);
            line(&mut image, (px, py), (px, py + 4.0), INK);
            x += 1000.0;
        }
        let (cx0, cy) = to_px(0.0, CORRIDOR_M);
        let (cx1, _) = to_px(x_max, CORRIDOR_M);
        let mut cx = cx0;
        while cx < cx1 {
            line(&mut image, (cx, cy), ((cx + 6.0).min(cx1), cy), [150, 150, 150]);
            cx += 12.0;
        }
        text(&mut image, ox + 4, cy as i64 - 4, &format!("{}", CORRIDOR_M as i64), 1, INK, None);
        text(&mut image, ox + 20, oy + PANEL_H - MARGIN_B - 4, "0", 1, INK, None);
        text(
            &mut image,
            ox + MARGIN_L,
            oy + PANEL_H - 18,
            &format!("along route (km, ticks 1 km), max {:.1}", x_max / 1e3),
            1,
            INK,
            None,
        );
        text(&mut image, ox + 4, oy + MARGIN_T + 60, "off", 1, INK, None);
        text(&mut image, ox + 4, oy + MARGIN_T + 70, "route", 1, INK, None);
        text(&mut image, ox + 4, oy + MARGIN_T + 80, "(m)", 1, INK, None);
        let flights: Vec<_> = results.flights.iter().filter(|f| f.set == *set).collect();
        for want_arrived in [false, true] {
            for flight in flights.iter().filter(|f| arrived(&f.termination) == want_arrived) {
                let Some(route) = routes.get(&flight.route_id) else { continue };
                let colour = if want_arrived { ARRIVED } else { FAILED };
                let points: Vec<(f64, f64)> = flight
                    .positions()
                    .iter()
                    .map(|p| {
                        let (distance, along) = route.project(*p);
                        to_px(along, distance)
                    })
                    .collect();
                for pair in points.windows(2) {
                    line(&mut image, pair[0], pair[1], colour);
                }
            }
        }
        let done = flights.iter().filter(|f| arrived(&f.termination)).count();
        text(&mut image, ox + MARGIN_L, oy + 6, &format!("{set}: {done}/{} arrived", flights.len()), 1, INK, None);
    }
    save(&image, path)
}
