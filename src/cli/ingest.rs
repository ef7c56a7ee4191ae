//! `uavnav ingest`: a flight log and its frames into a new or existing dataset, with the
//! summary of what was parsed, cleaned, matched and written.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context as _, Result};
use clap::{Args, ValueEnum};

use uavnav::camera::Camera;
use uavnav::dataset::Split;
use uavnav::ingest::log::clean::CleanOptions;
use uavnav::ingest::log::csv::{CsvOptions, LengthUnit, TimeUnit};
use uavnav::ingest::log::LogFormat;
use uavnav::ingest::{ingest, IngestOptions, Matching};

#[derive(Clone, Copy, ValueEnum)]
enum FormatArg {
    Csv,
    Srt,
    Exif,
    /// A UAV-VisLoc flight folder
    Visloc,
}

#[derive(Clone, Copy, ValueEnum)]
enum DatumArg {
    Ground,
    SeaLevel,
}

#[derive(Clone, Copy, ValueEnum)]
enum MatchArg {
    Name,
    Time,
}

#[derive(Clone, Copy, ValueEnum)]
enum TimeUnitArg {
    S,
    Ms,
    Us,
}

#[derive(Clone, Copy, ValueEnum)]
enum LengthUnitArg {
    M,
    Ft,
}

#[derive(Clone, Copy, ValueEnum)]
enum SplitArg {
    Train,
    Test,
}

#[derive(Args)]
#[command(after_help = "Examples:\n  \
uavnav ingest --log flight.csv --frames frames/ --out D            # CSV: time, lat, lon, altitude[, yaw, file]\n  \
uavnav ingest --log DJI_0001.SRT --frames frames/ --out D --append # frames named ..._<FrameCnt>.jpg\n  \
uavnav ingest --log photos/ --out D                               # geotagged JPEGs (EXIF GPS)\n  \
uavnav ingest --log UAV-VisLoc/03 --out D                         # a UAV-VisLoc flight on its own map\n  \
uavnav ingest --video DJI_0001.MP4 --out D                        # a DJI video and DJI_0001.SRT beside it\n  \
uavnav ingest --video DJI_0001.MP4 --log airdata.csv --out D      # a video on a CSV log's isVideo rows")]
pub struct IngestArgs {
    /// Flight log: a CSV file, a DJI .SRT track, a folder of geotagged JPEGs, or a UAV-VisLoc
    /// flight folder (NN/ with NN.csv and drone/) [default with --video: the .SRT beside the video]
    #[arg(long, required_unless_present = "video")]
    log: Option<PathBuf>,
    /// Folder of the frames (default: the log itself when it is a folder)
    #[arg(long, conflicts_with = "video")]
    frames: Option<PathBuf>,
    /// A video (DJI MP4) whose SRT track names its frames by FrameCnt, instead of --frames
    #[arg(long)]
    video: Option<PathBuf>,
    /// With --video: take one frame every this many seconds of flight
    /// [default: the dataset's capture interval, 3 s for a new dataset]
    #[arg(long, requires = "video")]
    every_s: Option<f64>,
    /// Orthophoto the positions are projected into (for --append: the dataset's map)
    /// [default: a UAV-VisLoc flight's satelliteNN.tif, else maps/DC_rgb.tif in the data folder]
    #[arg(long)]
    map: Option<PathBuf>,
    /// CRS for a map that carries none
    #[arg(long)]
    crs: Option<String>,
    /// Output dataset directory
    #[arg(long)]
    out: PathBuf,
    /// Add the flight to the existing dataset at --out (classes are re-run over all frames)
    #[arg(long)]
    append: bool,
    /// Replace --out if it exists (without --append)
    #[arg(long)]
    overwrite: bool,
    /// Log format (default: from the path)
    #[arg(long, value_enum)]
    format: Option<FormatArg>,
    /// Match frames to records by name (file name / frame number) or by EXIF time
    /// (default: by name when the log names frames)
    #[arg(long = "match", value_enum)]
    matching: Option<MatchArg>,
    /// Largest time difference between a frame and its record, seconds
    #[arg(long, default_value_t = 0.5)]
    tolerance_s: f64,
    /// Seconds added to the log's times before matching by time
    #[arg(long, default_value_t = 0.0)]
    time_offset_s: f64,
    /// CSV: time column (default: time, timestamp, t, ...)
    #[arg(long)]
    time_column: Option<String>,
    /// CSV: latitude column (default: lat, latitude)
    #[arg(long)]
    lat_column: Option<String>,
    /// CSV: longitude column (default: lon, lng, longitude)
    #[arg(long)]
    lon_column: Option<String>,
    /// CSV: altitude-above-ground column (default: alt, altitude, height, rel_alt)
    #[arg(long)]
    altitude_column: Option<String>,
    /// CSV: camera yaw column, degrees clockwise from north (default: yaw, heading)
    #[arg(long)]
    yaw_column: Option<String>,
    /// CSV: frame file column (default: file, filename, image, frame)
    #[arg(long)]
    file_column: Option<String>,
    /// CSV: unit of a numeric time column (date-time strings are read as such)
    #[arg(long, value_enum, default_value = "s")]
    time_unit: TimeUnitArg,
    /// CSV: unit of the altitude column when its header states none (`height(feet)`,
    /// `OSD.height [ft]` and the like are read as they say)
    #[arg(long, value_enum, default_value = "m")]
    altitude_unit: LengthUnitArg,
    /// Hours the camera's local clock is ahead of UTC: matching by time, puts EXIF times written
    /// without OffsetTimeOriginal on a UTC log's clock (AirData's datetime(utc), ISO times with
    /// Z); such a log is refused without it
    #[arg(long, allow_negative_numbers = true)]
    utc_offset_h: Option<f64>,
    /// Drop fixes implying a speed above this from the previous fix (GNSS jumps), m/s
    #[arg(long, default_value_t = 60.0)]
    max_speed_mps: f64,
    /// Keep only frames at least this far apart, metres (e.g. a dataset's frame spacing)
    #[arg(long)]
    resample_m: Option<f64>,
    /// Altitude above ground for logs that carry none, metres
    #[arg(long)]
    altitude_m: Option<f64>,
    /// The ground's height above sea level, metres: turns a log's sea-level heights (EXIF
    /// GPSAltitude, SRT abs_alt or [altitude: ...]) into heights above ground where it has no
    /// height above take-off
    #[arg(long, allow_negative_numbers = true)]
    ground_elevation_m: Option<f64>,
    /// UAV-VisLoc: what the table's `height` is measured from (the dataset does not say)
    #[arg(long, value_enum, default_value = "ground")]
    height_datum: DatumArg,
    /// The frames' horizontal field of view, degrees (default: from EXIF FocalLengthIn35mmFilm,
    /// or FocalLength and FocalPlaneXResolution, else the dataset camera's)
    #[arg(long)]
    hfov_deg: Option<f64>,
    /// Split of the ingested route
    #[arg(long, value_enum, default_value = "train")]
    split: SplitArg,
    /// Classes of a new dataset
    #[arg(long, default_value_t = 100)]
    classes: usize,
    /// Seed of a new dataset's class clustering
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A new dataset's camera: its horizontal field of view, degrees (default: the paper's,
    /// 79.9), for photos through a narrower lens (a 24 mm-equivalent DJI camera is about 72)
    #[arg(long, conflicts_with = "append")]
    camera_hfov_deg: Option<f64>,
}

pub fn run_ingest(args: IngestArgs) -> Result<ExitCode> {
    let log = match (&args.log, &args.video) {
        (Some(log), _) => log.clone(),
        (None, Some(video)) => uavnav::ingest::video::track_beside(video)
            .with_context(|| format!("{}: no .SRT track beside it; pass it with --log", video.display()))?,
        (None, None) => anyhow::bail!("--log is needed"),
    };
    let format = args.format.map(|f| match f {
        FormatArg::Csv => LogFormat::Csv,
        FormatArg::Srt => LogFormat::Srt,
        FormatArg::Exif => LogFormat::Exif,
        FormatArg::Visloc => LogFormat::VisLoc,
    });
    let visloc = if args.video.is_none() && format.unwrap_or_else(|| LogFormat::detect(&log)) == LogFormat::VisLoc {
        Some(uavnav::ingest::log::visloc::Flight::of(&log).with_context(|| {
            format!("{}: not a UAV-VisLoc flight folder (NN/ with NN.csv and drone/)", log.display())
        })?)
    } else {
        None
    };
    let frames = match (&args.frames, &args.video, &visloc) {
        (Some(dir), _, _) => dir.clone(),
        (None, Some(video), _) => video.clone(),
        (None, None, Some(flight)) => flight.photos.clone(),
        (None, None, None) if log.is_dir() => log.clone(),
        (None, None, None) => {
            anyhow::bail!("--frames (or --video) is needed unless --log is a folder of geotagged JPEGs")
        }
    };
    if let Some(spacing) = args.resample_m {
        anyhow::ensure!(spacing.is_finite() && spacing > 0.0, "--resample-m must be a positive number of metres");
    }
    anyhow::ensure!(args.max_speed_mps.is_finite() && args.max_speed_mps > 0.0, "--max-speed-mps must be positive");
    let options = IngestOptions {
        log: log.clone(),
        video: args.video.clone(),
        every_s: args.every_s,
        format,
        frames,
        map: match (&args.map, visloc.as_ref().and_then(|f| f.map.clone())) {
            (Some(map), _) => map.clone(),
            (None, Some(map)) => map,
            (None, None) => super::default_map(),
        },
        crs_override: args.crs.clone(),
        out: args.out.clone(),
        append: args.append,
        overwrite: args.overwrite,
        matching: args.matching.map(|m| match m {
            MatchArg::Name => Matching::Name,
            MatchArg::Time => Matching::Time,
        }),
        tolerance_s: args.tolerance_s,
        time_offset_s: args.time_offset_s,
        csv: CsvOptions {
            time: args.time_column.clone(),
            lat: args.lat_column.clone(),
            lon: args.lon_column.clone(),
            altitude: args.altitude_column.clone(),
            yaw: args.yaw_column.clone(),
            file: args.file_column.clone(),
            time_unit: match args.time_unit {
                TimeUnitArg::S => TimeUnit::S,
                TimeUnitArg::Ms => TimeUnit::Ms,
                TimeUnitArg::Us => TimeUnit::Us,
            },
            altitude_unit: match args.altitude_unit {
                LengthUnitArg::M => LengthUnit::M,
                LengthUnitArg::Ft => LengthUnit::Ft,
            },
            ..CsvOptions::default()
        },
        clean: CleanOptions { max_speed_mps: args.max_speed_mps },
        resample_m: args.resample_m,
        altitude_m: args.altitude_m,
        ground_elevation_m: args.ground_elevation_m,
        utc_offset_h: args.utc_offset_h,
        height_datum: match args.height_datum {
            DatumArg::Ground => uavnav::ingest::log::visloc::HeightDatum::Ground,
            DatumArg::SeaLevel => uavnav::ingest::log::visloc::HeightDatum::SeaLevel,
        },
        hfov_deg: args.hfov_deg,
        split: match args.split {
            SplitArg::Train => Split::Train,
            SplitArg::Test => Split::Test,
        },
        classes: args.classes,
        camera: match args.camera_hfov_deg {
            Some(hfov_deg) => Camera { hfov_deg, ..Camera::paper() },
            None => Camera::paper(),
        },
        seed: args.seed,
    };
    let progress = super::bar(0, "decode");
    let what = args.video.as_ref().unwrap_or(&log);
    let summary = ingest(&options, &progress).with_context(|| format!("ingesting {}", what.display()))?;
    progress.finish_and_clear();
    let s = &summary;
    let c = &s.cleaning;
    println!(
        "ingested {} ({}{}) into {}: route {}, {} frames, {:.0} m",
        what.display(),
        s.format.as_str(),
        s.matching
            .map_or(String::new(), |m| format!(", matched by {}", if m == Matching::Name { "name" } else { "time" })),
        args.out.display(),
        s.route_id,
        s.frames,
        s.length_m
    );
    println!(
        "  log: {} records read, {} unparseable entries; cleaning dropped {} invalid ({} without a fix), {} non-monotonic, {} duplicate, {} jump(s); {} off the map",
        c.input, s.log_problems, c.invalid, c.no_fix, c.non_monotonic, c.duplicates, c.jumps, s.off_map
    );
    if let Some(note) = &s.order_note {
        println!("  order: {note}");
    }
    if let Some(note) = &s.height_note {
        println!("  heights: {note}");
    }
    if let Some(note) = &s.map_note {
        println!("  map: {note}");
    }
    if let Some(note) = &s.recording_note {
        println!("  recording: {note}");
    }
    if let Some(lens) = &s.lens {
        let range = if lens.hfov_deg_max - lens.hfov_deg_min < 0.05 {
            format!("{:.1} deg", lens.hfov_deg_min)
        } else {
            format!("{:.1}-{:.1} deg", lens.hfov_deg_min, lens.hfov_deg_max)
        };
        println!(
            "  lens: {range} wide ({}); {} oblique frame(s) dropped, {} not holding the dataset camera's footprint",
            lens.source.describe(),
            s.oblique_frames,
            s.uncovered_frames
        );
    }
    match &s.video {
        Some(v) => println!(
            "  video: {} frames of {}x{} at {:.3} fps{}; {} taken, one every {} s; track blocks: {} missing, {} repeated, {} past the video's end; largest drift {:.3} s; {} dropped by resampling, {} turned to face the track",
            v.video_frames,
            v.width,
            v.height,
            v.fps,
            if v.variable_rate { " (variable rate)" } else { "" },
            v.taken.len(),
            v.every_s,
            v.blocks_missing,
            v.blocks_extra,
            v.blocks_beyond_video,
            v.largest_drift_s,
            s.resampled_out,
            s.rotated_frames
        ),
        None => println!(
            "  frames: {} files, {} without a record, {} unreadable, {} dropped by resampling, {} turned to face the track",
            s.frame_files, s.unmatched_frames, s.unreadable_frames, s.resampled_out, s.rotated_frames
        ),
    }
    println!("  dataset: {} routes, {} frames", s.dataset_routes, s.dataset_frames);
    for problem in s.problems.iter().take(10) {
        println!("  note: {problem}");
    }
    if s.problems.len() > 10 {
        println!("  note: ... and {} more", s.problems.len() - 10);
    }
    Ok(ExitCode::SUCCESS)
}
