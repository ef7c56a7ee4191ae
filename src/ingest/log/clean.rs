//! Track cleaning: what a GNSS log should not contain, dropped and counted so the summary can
//! say what was removed and why.

use serde::{Deserialize, Serialize};

use super::LogRecord;

/// Thresholds of the cleaning.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CleanOptions {
    /// A fix further from the previous kept one than this speed allows is a GNSS jump, m/s.
    pub max_speed_mps: f64,
}

impl Default for CleanOptions {
    fn default() -> Self {
        CleanOptions { max_speed_mps: 60.0 }
    }
}

pub use crate::dataset::provenance::CleanReport;

/// Ground distance between two fixes, metres (equirectangular; exact enough below 10 km).
pub fn ground_distance_m(a: &LogRecord, b: &LogRecord) -> f64 {
    const EARTH_RADIUS_M: f64 = 6_371_008.8;
    let mean_lat = (0.5 * (a.lat_deg + b.lat_deg)).to_radians();
    let dx = (b.lon_deg - a.lon_deg).to_radians() * mean_lat.cos();
    let dy = (b.lat_deg - a.lat_deg).to_radians();
    EARTH_RADIUS_M * dx.hypot(dy)
}

fn valid(record: &LogRecord) -> bool {
    let finite = record.lat_deg.is_finite() && record.lon_deg.is_finite();
    finite
        && record.lat_deg.abs() <= 90.0
        && record.lon_deg.abs() <= 180.0
        && !(record.lat_deg == 0.0 && record.lon_deg == 0.0)
        && record.time_s.is_some_and(f64::is_finite)
        && record.altitude_m.is_none_or(f64::is_finite)
        && record.yaw_deg.is_none_or(f64::is_finite)
}

/// Drops invalid, non-monotonic, duplicate and jumping fixes, in log order.
pub fn clean(records: Vec<LogRecord>, options: &CleanOptions) -> (Vec<LogRecord>, CleanReport) {
    let mut report = CleanReport { input: records.len(), ..Default::default() };
    let mut kept: Vec<LogRecord> = Vec::with_capacity(records.len());
    for record in records {
        if !valid(&record) {
            report.invalid += 1;
            report.no_fix += usize::from(record.lat_deg == 0.0 && record.lon_deg == 0.0);
            continue;
        }
        if let Some(previous) = kept.last() {
            let (t0, t1) = (previous.time_s.unwrap_or(0.0), record.time_s.unwrap_or(0.0));
            let distance = ground_distance_m(previous, &record);
            if t1 <= t0 {
                if t1 == t0 && distance < 1e-3 {
                    report.duplicates += 1;
                } else {
                    report.non_monotonic += 1;
                }
                continue;
            }
            if distance / (t1 - t0) > options.max_speed_mps {
                report.jumps += 1;
                continue;
            }
        }
        kept.push(record);
    }
    report.kept = kept.len();
    (kept, report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fix(time_s: f64, lat_deg: f64, lon_deg: f64) -> LogRecord {
        LogRecord::at(0, Some(time_s), lat_deg, lon_deg)
    }

    #[test]
    fn each_kind_of_bad_fix_is_dropped_and_counted() {
        let step = 10.0 / 111_195.0; // about 10 m of latitude
        let records = vec![
            fix(0.0, 38.0, -77.0),
            fix(1.0, 38.0 + step, -77.0),
            fix(1.0, 38.0 + step, -77.0),       // duplicate
            fix(0.5, 38.0 + 2.0 * step, -77.0), // back in time
            fix(2.0, f64::NAN, -77.0),          // NaN
            fix(2.0, 91.0, -77.0),              // out of range
            fix(2.0, 0.0, 0.0),                 // no fix
            fix(3.0, 38.1, -77.0),              // 11 km in 2 s
            fix(3.0, 38.0 + 2.0 * step, -77.0),
        ];
        let (kept, report) = clean(records, &CleanOptions::default());
        assert_eq!(kept.iter().map(|r| r.time_s.unwrap()).collect::<Vec<_>>(), vec![0.0, 1.0, 3.0]);
        assert_eq!(
            report,
            CleanReport { input: 9, invalid: 3, no_fix: 1, non_monotonic: 1, duplicates: 1, jumps: 1, kept: 3 }
        );
    }
}
