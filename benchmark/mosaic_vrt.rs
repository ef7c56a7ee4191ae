//! Writes a GDAL VRT that tiles an orthophoto NX times across and NY times down (the default map
//! by default): a map larger than memory from data already here, for benchmark/map_windows.sh.
//!
//! Usage: `mosaic_vrt OUT.vrt [NX NY [SOURCE]]` (default 20 x 20 of the default map).

// A command that reports what it wrote.
#![allow(clippy::print_stdout)]

use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(out) = args.first().map(PathBuf::from) else {
        eprintln!("usage: mosaic_vrt OUT.vrt [NX NY [SOURCE]]");
        return ExitCode::from(2);
    };
    let count = |i: usize| args.get(i).map_or(Ok(20), |s| s.parse::<usize>());
    let (Ok(nx), Ok(ny)) = (count(1), count(2)) else {
        eprintln!("NX and NY are whole numbers");
        return ExitCode::from(2);
    };
    let source = args.get(3).map_or_else(|| uavnav::datadir::locate(uavnav::datadir::DEFAULT_MAP), PathBuf::from);
    match uavnav::geo::write_mosaic_vrt(&source, nx, ny, &out) {
        Ok(()) => {
            println!("{}: {nx} x {ny} of {}", out.display(), source.display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
