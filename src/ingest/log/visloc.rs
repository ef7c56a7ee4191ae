//! UAV-VisLoc's layout: one folder per flight, `NN/NN.csv` (one row per photo: `num, filename,
//! date, lat, lon, height, Omega, Kappa, Phi1, Phi2`), the photos in `NN/drone/`, the flight's
//! satellite map `NN/satelliteNN.tif`, and beside the flight folders one table of every map's
//! corners, `satellite_coordinates_range.csv` (published with a space in its name, `satellite_
//! coordinates_range.csv`; columns `mapname, LT_lat_map, LT_lon_map, RB_lat_map, RB_lon_map,
//! region`), which georeferences a map that carries no georeference of its own.
//!
//! What the dataset states and what is assumed: `lat`/`lon` are the photo's centre; `Omega` is
//! the pitch and `Kappa` the roll away from straight down (a photo tilted more than the oblique
//! limit is dropped, as for any log); `Phi1` is the yaw, more trustworthy than `Phi2`, which is
//! taken only where `Phi1` is empty; yaws are read as compass headings (degrees clockwise from
//! north). The datum of `height` is not stated: it is read as metres above the ground unless
//! the ingest is told it is above sea level.

use std::path::{Path, PathBuf};

use super::csv::fields;
use super::time::parse_datetime;
use super::{read_text, FrameKey, LineProblem, LogError, LogRecord, ParsedLog, SeaLevel};
use crate::geo::LatLon;

/// The names the corners table is published under (the space is in the published file).
pub const CORNERS_FILES: [&str; 2] = ["satellite_ coordinates_range.csv", "satellite_coordinates_range.csv"];

/// What the `height` column is measured from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HeightDatum {
    /// Metres above the ground (the default: the dataset does not say).
    #[default]
    Ground,
    /// Metres above sea level (the ingest then needs the ground's elevation).
    SeaLevel,
}

/// The files of one flight folder.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    pub folder: PathBuf,
    /// `NN`: the folder's name.
    pub name: String,
    pub table: PathBuf,
    pub photos: PathBuf,
    /// `satelliteNN.tif`, when it is there.
    pub map: Option<PathBuf>,
    /// The corners table beside the flight folder, when it is there.
    pub corners: Option<PathBuf>,
}

impl Flight {
    /// The flight in `folder`, if the folder is laid out as UAV-VisLoc lays one out (a table
    /// named after the folder and a `drone/` folder of photos).
    pub fn of(folder: &Path) -> Option<Flight> {
        if !crate::dataset::provenance::is_visloc_flight(folder) {
            return None;
        }
        let name = folder.file_name()?.to_str()?.to_string();
        let table = folder.join(format!("{name}.csv"));
        let photos = folder.join("drone");
        let map = ["tif", "TIF", "tiff"]
            .iter()
            .map(|ext| folder.join(format!("satellite{name}.{ext}")))
            .find(|p| p.is_file());
        let root = folder.parent().map(Path::to_path_buf).unwrap_or_default();
        let corners = CORNERS_FILES.iter().map(|f| root.join(f)).find(|p| p.is_file());
        Some(Flight { folder: folder.to_path_buf(), name, table, photos, map, corners })
    }
}

/// The corners of map `map_file` (a file name such as `satellite03.tif`) in the corners table:
/// its left-top and right-bottom latitude/longitude. A row names its map as the file
/// (`satellite03.tif`) or by the flight alone (`03.tif`, as the sample package writes it).
///
/// # Errors
/// No header, no such columns, no row for the map, or corners that are not numbers.
pub fn corners(text: &str, map_file: &str) -> Result<(LatLon, LatLon), String> {
    let mut lines = text.lines().map(|l| l.trim_start_matches('\u{feff}')).filter(|l| !l.trim().is_empty());
    let header_line = lines.next().ok_or("empty table: no header line")?;
    let separator = if header_line.contains(',') { ',' } else { ' ' };
    let split = |line: &str| -> Result<Vec<String>, String> {
        if separator == ',' {
            fields(line, ',')
        } else {
            Ok(line.split_whitespace().map(str::to_string).collect())
        }
    };
    let header: Vec<String> = split(header_line)?.into_iter().map(|h| h.to_ascii_lowercase()).collect();
    let column = |name: &str| {
        header.iter().position(|h| h == name).ok_or_else(|| format!("no {name} column (header: {})", header.join(", ")))
    };
    let (name, lt_lat, lt_lon, rb_lat, rb_lon) = (
        column("mapname")?,
        column("lt_lat_map")?,
        column("lt_lon_map")?,
        column("rb_lat_map")?,
        column("rb_lon_map")?,
    );
    let wanted = map_file.to_ascii_lowercase();
    let flight_only = wanted.strip_prefix("satellite").unwrap_or(&wanted).to_string();
    for (i, line) in lines.enumerate() {
        let row = split(line)?;
        let Some(mapname) = row.get(name).map(|m| m.to_ascii_lowercase()) else { continue };
        if mapname != wanted && mapname != flight_only {
            continue;
        }
        let number = |c: usize| -> Result<f64, String> {
            let text = row.get(c).map(String::as_str).unwrap_or("");
            text.parse::<f64>().map_err(|_| format!("row {} ({mapname}): {:?} is not a number", i + 2, text))
        };
        return Ok((
            LatLon { lat_deg: number(lt_lat)?, lon_deg: number(lt_lon)? },
            LatLon { lat_deg: number(rb_lat)?, lon_deg: number(rb_lon)? },
        ));
    }
    Err(format!("no row for {map_file} (nor {flight_only})"))
}

/// Reads the corners of `map_file` from the table at `path`.
///
/// # Errors
/// As [`corners`], and an unreadable file.
pub fn read_corners(path: &Path, map_file: &str) -> Result<(LatLon, LatLon), LogError> {
    let text = read_text(path)?;
    corners(&text, map_file).map_err(|reason| LogError::Format { path: path.to_path_buf(), reason })
}

/// Parses a flight's table; `file` names it in problems.
///
/// Times: the `date` column when every row's is a date-time and they increase; otherwise the
/// rows' `num`, as seconds (the photos are matched by file name, and `num` keeps their order),
/// which `ParsedLog::time_column` says.
///
/// # Errors
/// No header, or a column of the layout missing.
pub fn parse(text: &str, file: &str, datum: HeightDatum) -> Result<ParsedLog, String> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let (_, header_line) = lines.next().ok_or("empty table: no header line")?;
    let header: Vec<String> = fields(header_line.trim_start_matches('\u{feff}'), ',')
        .map_err(|e| format!("header: {e}"))?
        .into_iter()
        .map(|h| h.to_ascii_lowercase())
        .collect();
    let column = |name: &str| {
        header
            .iter()
            .position(|h| h == name)
            .ok_or_else(|| format!("no {name} column: not a UAV-VisLoc flight table (header: {})", header.join(", ")))
    };
    let (num, filename, date, lat, lon, height) =
        (column("num")?, column("filename")?, column("date")?, column("lat")?, column("lon")?, column("height")?);
    let (omega, kappa, phi1, phi2) = (column("omega")?, column("kappa")?, column("phi1")?, column("phi2")?);
    let mut log = ParsedLog::default();
    let mut dates: Vec<Option<f64>> = Vec::new();
    let mut numbers: Vec<f64> = Vec::new();
    for (index, line) in lines {
        let line_number = index + 1;
        let parsed = (|| -> Result<(LogRecord, Option<f64>, f64), String> {
            let row = fields(line, ',')?;
            let get = |c: usize| row.get(c).map(String::as_str).unwrap_or("");
            let number = |c: usize| -> Result<f64, String> {
                let text = get(c);
                text.parse::<f64>().map_err(|_| format!("{} {text:?} is not a number", header[c]))
            };
            let optional = |c: usize| -> Result<Option<f64>, String> {
                if get(c).is_empty() {
                    Ok(None)
                } else {
                    number(c).map(Some)
                }
            };
            let name = get(filename);
            if name.is_empty() {
                return Err("no filename".into());
            }
            let metres = number(height)?;
            // The larger of the pitch and roll away from straight down, as a gimbal pitch.
            let tilt = match (optional(omega)?, optional(kappa)?) {
                (None, None) => None,
                (a, b) => Some(a.unwrap_or(0.0).abs().max(b.unwrap_or(0.0).abs())),
            };
            let record = LogRecord {
                altitude_m: (datum == HeightDatum::Ground).then_some(metres),
                sea_level: (datum == HeightDatum::SeaLevel)
                    .then_some(SeaLevel { metres, tag: "UAV-VisLoc height (--height-datum sea-level)" }),
                yaw_deg: optional(phi1)?.or(optional(phi2)?),
                pitch_deg: tilt.map(|t| t - 90.0),
                frame: Some(FrameKey::File(name.to_string())),
                ..LogRecord::at(line_number, None, number(lat)?, number(lon)?)
            };
            Ok((record, parse_datetime(get(date)), number(num)?))
        })();
        match parsed {
            Ok((record, when, n)) => {
                log.records.push(record);
                dates.push(when);
                numbers.push(n);
            }
            Err(reason) => log.problems.push(LineProblem { file: file.to_string(), line: line_number, reason }),
        }
    }
    let dated = dates.iter().all(Option::is_some) && dates.windows(2).all(|w| w[1] > w[0]);
    let times: Vec<f64> = if dated { dates.into_iter().flatten().collect() } else { numbers };
    for (record, time) in log.records.iter_mut().zip(times) {
        record.time_s = Some(time);
    }
    log.time_column = Some(if dated { header[date].clone() } else { format!("{} (the rows' order)", header[num]) });
    log.height_note = Some(match datum {
        HeightDatum::Ground => "UAV-VisLoc `height` read as metres above the ground (the dataset does not state its \
                                datum; --height-datum sea-level reads it as above sea level)"
            .to_string(),
        HeightDatum::SeaLevel => "UAV-VisLoc `height` read as metres above sea level (--height-datum sea-level)".into(),
    });
    Ok(log)
}

/// Reads and parses a flight's table.
///
/// # Errors
/// Unreadable file; no header or a column of the layout missing.
pub fn read(path: &Path, datum: HeightDatum) -> Result<ParsedLog, LogError> {
    let text = read_text(path)?;
    parse(&text, &path.display().to_string(), datum)
        .map_err(|reason| LogError::Format { path: path.to_path_buf(), reason })
}

#[cfg(test)]
mod tests {
    use super::*;

    const TABLE: &str = "num,filename,date,lat,lon,height,Omega,Kappa,Phi1,Phi2\n\
                         1,03_0001.JPG,2022/11/29 10:00:00,32.351,120.051,466.2,1.5,-0.5,45.0,44.1\n\
                         2,03_0002.JPG,2022/11/29 10:00:03,32.352,120.052,466.8,0.2,-12.0,,12.0\n\
                         3,03_0003.JPG,2022/11/29 10:00:06,north,120.053,467.0,0.1,0.2,50.0,49.0\n";

    #[test]
    fn a_flight_table_gives_positions_heights_yaws_and_tilts() {
        let log = parse(TABLE, "03.csv", HeightDatum::Ground).unwrap();
        assert_eq!(log.records.len(), 2);
        assert_eq!(log.problems.len(), 1);
        assert!(log.problems[0].reason.contains("lat \"north\""), "{:?}", log.problems);
        let (a, b) = (&log.records[0], &log.records[1]);
        assert_eq!(a.frame, Some(FrameKey::File("03_0001.JPG".into())));
        assert_eq!((a.lat_deg, a.lon_deg, a.altitude_m), (32.351, 120.051, Some(466.2)));
        assert_eq!(a.yaw_deg, Some(45.0));
        assert_eq!(a.pitch_deg, Some(-88.5));
        // No Phi1: Phi2. The roll of 12 degrees is the tilt.
        assert_eq!(b.yaw_deg, Some(12.0));
        assert_eq!(b.pitch_deg, Some(-78.0));
        assert_eq!(b.time_s.unwrap() - a.time_s.unwrap(), 3.0);
        assert_eq!(log.time_column.as_deref(), Some("date"));
        assert!(log.height_note.unwrap().contains("above the ground"));
    }

    #[test]
    fn undated_rows_keep_their_order_and_sea_level_heights_are_kept_apart() {
        let table = "\u{feff}num,filename,date,lat,lon,height,Omega,Kappa,Phi1,Phi2\n\
                     1,a.JPG,2022-11-29,1.0,2.0,400,0,0,0,0\n\
                     2,b.JPG,2022-11-29,1.0,2.0,401,0,0,0,0\n";
        let log = parse(table, "t.csv", HeightDatum::SeaLevel).unwrap();
        assert_eq!(log.records.iter().map(|r| r.time_s.unwrap()).collect::<Vec<_>>(), vec![1.0, 2.0]);
        assert_eq!(log.time_column.as_deref(), Some("num (the rows' order)"));
        assert_eq!(log.records[1].altitude_m, None);
        assert_eq!(log.records[1].sea_level.unwrap().metres, 401.0);
        let other = "num,filename,lat,lon\n1,a.JPG,1,2\n";
        assert!(parse(other, "t.csv", HeightDatum::Ground).unwrap_err().contains("no date column"));
    }

    #[test]
    fn corners_are_found_by_map_file_or_flight_name() {
        let table = "mapname,LT_lat_map,LT_lon_map,RB_lat_map,RB_lon_map,region\n\
                     satellite01.tif,30.0,120.0,29.9,120.1,Here\n\
                     03.tif,32.4,120.0,32.3,120.1,Taizhou\n";
        let (lt, rb) = corners(table, "satellite03.tif").unwrap();
        assert_eq!((lt.lat_deg, lt.lon_deg, rb.lat_deg, rb.lon_deg), (32.4, 120.0, 32.3, 120.1));
        assert_eq!(corners(table, "satellite01.tif").unwrap().0.lat_deg, 30.0);
        assert!(corners(table, "satellite05.tif").unwrap_err().contains("no row for satellite05.tif"));
        let spaced = "mapname LT_lat_map LT_lon_map RB_lat_map RB_lon_map region\nsatellite03.tif 1 2 0.5 2.5 X\n";
        assert_eq!(corners(spaced, "satellite03.tif").unwrap().1.lon_deg, 2.5);
        let bad = "mapname,LT_lat_map,LT_lon_map,RB_lat_map,RB_lon_map,region\n03.tif,x,1,1,1,r\n";
        assert!(corners(bad, "satellite03.tif").unwrap_err().contains("\"x\" is not a number"));
    }
}
