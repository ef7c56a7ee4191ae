//! Plots a person would rather look at, as SVG drawn with plotters (axes with units, a legend;
//! text is left to the viewer's fonts): each set's flown tracks over the orthophoto (arrived
//! green, failed red, ideal route black, end points white), and each flight's distance from
//! the ideal route along the route, one panel per set.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{ReportError, RunResults};
use crate::dataset::preview::MapCanvas;
use crate::geo::{MapPoint, Orthophoto};
use crate::metrics::{Termination, CORRIDOR_M};

const ARRIVED: RGBColor = RGBColor(30, 170, 50);
const FAILED: RGBColor = RGBColor(220, 40, 40);
const IDEAL: RGBColor = RGBColor(0, 0, 0);
const FONT: &str = "sans-serif";

fn arrived(termination: &Termination) -> bool {
    matches!(termination, Termination::Arrived)
}

fn fail(path: &Path) -> impl Fn(String) -> ReportError + '_ {
    move |reason| ReportError::Plot { path: path.to_path_buf(), reason }
}

fn write(path: &Path, svg: &str) -> Result<(), ReportError> {
    std::fs::write(path, svg).map_err(|e| fail(path)(e.to_string()))
}

/// A standard base64 encoding (for the map embedded in a track plot).
fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [chunk[0], *chunk.get(1).unwrap_or(&0), *chunk.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for (i, shift) in [18, 12, 6, 0].into_iter().enumerate() {
            if i <= chunk.len() {
                out.push(ALPHABET[((n >> shift) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// The flights of one set over the map, as SVG: the map (reduced, grey) under axes in
/// kilometres of the map's CRS.
///
/// # Errors
/// Drawing or encoding failure.
pub fn tracks_svg(results: &RunResults, map: &Orthophoto, set: &str, path: &Path) -> Result<String, ReportError> {
    let err = fail(path);
    let canvas = MapCanvas::muted(map).map_err(|e| err(e.to_string()))?;
    let bounds = map.georef.bounds();
    let (w_m, h_m) = (bounds.max_x_m - bounds.min_x_m, bounds.max_y_m - bounds.min_y_m);
    let plot_w = 860u32;
    let plot_h = ((f64::from(plot_w) * h_m / w_m).round() as u32).clamp(200, 1600);
    let (left, bottom, top, right) = (70u32, 50u32, 40u32, 20u32);
    let size = (plot_w + left + right, plot_h + top + bottom);
    let flights: Vec<_> = results.flights.iter().filter(|f| f.set == set).collect();
    let done = flights.iter().filter(|f| arrived(&f.termination)).count();
    let km = |v: &f64| format!("{:.1}", v / 1e3);
    let mut svg = String::new();
    let plot_area = {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("{} / {set}: {done} of {} arrived", results.label(), flights.len()), (FONT, 18))
            .margin_right(right)
            .x_label_area_size(bottom)
            .y_label_area_size(left)
            .build_cartesian_2d(bounds.min_x_m..bounds.max_x_m, bounds.min_y_m..bounds.max_y_m)
            .map_err(|e| err(e.to_string()))?;
        let crs = map.georef.crs_code.clone().unwrap_or_else(|| map.georef.crs_name.clone());
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(format!("easting (km, {crs})"))
            .y_desc("northing (km)")
            .x_label_formatter(&km)
            .y_label_formatter(&km)
            .draw()
            .map_err(|e| err(e.to_string()))?;
        let to_xy = |p: &[f64; 2]| (p[0], p[1]);
        let mut first = true;
        for route in results.routes.iter().filter(|r| flights.iter().any(|f| f.route_id == r.route_id)) {
            let series = chart
                .draw_series(LineSeries::new(route.plan.iter().map(to_xy), IDEAL.stroke_width(3)))
                .map_err(|e| err(e.to_string()))?;
            if std::mem::take(&mut first) {
                series
                    .label("ideal route")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], IDEAL.stroke_width(3)));
            }
        }
        // Failed flights first, so arrived ones stay visible where they overlap.
        for (want, colour, label) in [(false, FAILED, "did not arrive"), (true, ARRIVED, "arrived")] {
            let mut first = true;
            for flight in flights.iter().filter(|f| arrived(&f.termination) == want) {
                let series = chart
                    .draw_series(LineSeries::new(flight.track_true.iter().map(to_xy), colour.stroke_width(1)))
                    .map_err(|e| err(e.to_string()))?;
                if std::mem::take(&mut first) {
                    series
                        .label(label)
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
                }
            }
        }
        chart
            .draw_series(flights.iter().map(|f| Circle::new((f.end[0], f.end[1]), 4, WHITE.filled())))
            .map_err(|e| err(e.to_string()))?
            .label("end point")
            .legend(|(x, y)| Circle::new((x + 10, y), 4, BLACK.stroke_width(1)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 13))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
        chart.plotting_area().get_pixel_range()
    };
    // The map goes under everything plotted: right after the white background.
    // The muted map is grey: one channel, filtered per row, compresses several times smaller.
    let grey = image::DynamicImage::ImageRgb8(canvas.image).into_luma8();
    let mut png = Vec::new();
    {
        use image::codecs::png::{CompressionType, FilterType, PngEncoder};
        grey.write_with_encoder(PngEncoder::new_with_quality(&mut png, CompressionType::Best, FilterType::Adaptive))
            .map_err(|e| err(e.to_string()))?;
    }
    let (xs, ys) = plot_area;
    let image = format!(
        "<image x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" preserveAspectRatio=\"none\" href=\"data:image/png;base64,{}\"/>\n",
        xs.start,
        ys.start,
        xs.end - xs.start,
        ys.end - ys.start,
        base64(&png)
    );
    let at = svg.find("/>\n").map(|i| i + 3).ok_or_else(|| err("the SVG has no background".into()))?;
    svg.insert_str(at, &image);
    Ok(svg)
}

/// [`tracks_svg`] written to `path`.
///
/// # Errors
/// Drawing, encoding or writing failure.
pub fn tracks(results: &RunResults, map: &Orthophoto, set: &str, path: &Path) -> Result<(), ReportError> {
    write(path, &tracks_svg(results, map, set, path)?)
}

fn route_error_panel(
    area: &DrawingArea<SVGBackend, Shift>,
    results: &RunResults,
    set: &str,
    x_max_km: f64,
) -> Result<(), String> {
    let routes = results.polylines();
    let flights: Vec<_> = results.flights.iter().filter(|f| f.set == set).collect();
    let done = flights.iter().filter(|f| arrived(&f.termination)).count();
    let y_max = 1.25 * CORRIDOR_M;
    let mut chart = ChartBuilder::on(area)
        .caption(format!("{set}: {done} of {} arrived", flights.len()), (FONT, 15))
        .margin(8)
        .x_label_area_size(36)
        .y_label_area_size(48)
        .build_cartesian_2d(0.0..x_max_km, 0.0..y_max)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("along the route (km)")
        .y_desc("off the route (m)")
        .label_style((FONT, 11))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(|e| e.to_string())?;
    chart
        .draw_series(DashedLineSeries::new(
            [(0.0, CORRIDOR_M), (x_max_km, CORRIDOR_M)],
            6,
            4,
            BLACK.mix(0.5).stroke_width(1),
        ))
        .map_err(|e| e.to_string())?
        .label(format!("corridor ({CORRIDOR_M:.0} m)"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.5)));
    for (want, colour, label) in [(false, FAILED, "did not arrive"), (true, ARRIVED, "arrived")] {
        let mut first = true;
        for flight in flights.iter().filter(|f| arrived(&f.termination) == want) {
            let Some(route) = routes.get(&flight.route_id) else { continue };
            let points: Vec<(f64, f64)> = flight
                .track_true
                .iter()
                .map(|p| {
                    let (distance, along) = route.project(MapPoint::new(p[0], p[1]));
                    (along / 1e3, distance.min(y_max))
                })
                .collect();
            let series =
                chart.draw_series(LineSeries::new(points, colour.stroke_width(1))).map_err(|e| e.to_string())?;
            if std::mem::take(&mut first) {
                series
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 11))
        .draw()
        .map_err(|e| e.to_string())
}

/// Distance from the ideal route against progress along it, one panel per set, as SVG.
///
/// # Errors
/// Drawing failure.
pub fn route_error_svg(results: &RunResults, path: &Path) -> Result<String, ReportError> {
    let sets: Vec<&str> = results.scenario.sets.iter().map(|s| s.name.as_str()).collect();
    let columns = 3usize.min(sets.len().max(1));
    let rows = sets.len().div_ceil(columns).max(1);
    let x_max_km = results.polylines().values().map(|r| r.length_m() / 1e3).fold(0.1, f64::max);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (420 * columns as u32, 280 * rows as u32)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(path)(e.to_string()))?;
        for (panel, set) in root.split_evenly((rows, columns)).iter().zip(&sets) {
            route_error_panel(panel, results, set, x_max_km).map_err(fail(path))?;
        }
        root.present().map_err(|e| fail(path)(e.to_string()))?;
    }
    Ok(svg)
}

/// [`route_error_svg`] written to `path`.
///
/// # Errors
/// Drawing or writing failure.
pub fn route_error(results: &RunResults, path: &Path) -> Result<(), ReportError> {
    write(path, &route_error_svg(results, path)?)
}

#[cfg(test)]
mod tests {
    #[test]
    fn base64_pads_like_the_standard() {
        assert_eq!(super::base64(b""), "");
        assert_eq!(super::base64(b"f"), "Zg==");
        assert_eq!(super::base64(b"fo"), "Zm8=");
        assert_eq!(super::base64(b"foo"), "Zm9v");
        assert_eq!(super::base64(b"foobar"), "Zm9vYmFy");
    }
}
