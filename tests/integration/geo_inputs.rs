//! Opening orthophotos: projected, geographic and world-file rasters, and refusing bad ones.

use std::path::Path;

use gdal::raster::{Buffer, ColorInterpretation};
use gdal::spatial_ref::SpatialRef;
use gdal::DriverManager;
use tempfile::tempdir;
use uavnav::camera::{Camera, Pose, Renderer};
use uavnav::geo::{GeoError, LatLon, MapPoint, MetricFrame, OpenOptions, Orthophoto, Window};

use crate::fixture;

/// Writes a GeoTIFF whose band `b` holds `value(b, col, row)`.
fn write_tiff(
    path: &Path,
    size: usize,
    bands: usize,
    transform: Option<[f64; 6]>,
    epsg: Option<u32>,
    value: impl Fn(usize, usize, usize) -> u8,
) {
    let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = driver.create_with_band_type::<u8, _>(path, size, size, bands).unwrap();
    if let Some(t) = transform {
        ds.set_geo_transform(&t).unwrap();
    }
    if let Some(code) = epsg {
        ds.set_spatial_ref(&SpatialRef::from_epsg(code).unwrap()).unwrap();
    }
    for b in 1..=bands {
        let data: Vec<u8> = (0..size * size).map(|i| value(b, i % size, i / size)).collect();
        let mut band = ds.rasterband(b).unwrap();
        band.write((0, 0), (size, size), &mut Buffer::new((size, size), data)).unwrap();
        if b == 4 {
            band.set_color_interpretation(ColorInterpretation::AlphaBand).unwrap();
        }
    }
}

/// Every pixel of a map as interleaved RGB, however it is held.
fn all_rgb(map: &Orthophoto) -> Vec<u8> {
    let (width, height) = (map.width_px(), map.height_px());
    let mut rgb = vec![0u8; width * height * 3];
    map.pixels().read_rgb(Window { col: 0, row: 0, width, height }, &mut rgb).unwrap();
    rgb
}

#[test]
fn default_map_crop_is_utm_18n_and_round_trips_through_wgs84() {
    let map = Orthophoto::open(&fixture("dc_crop_320.tif"), &OpenOptions::default()).unwrap();
    assert_eq!(map.georef.crs_code.as_deref(), Some("EPSG:26918"));
    assert!(matches!(map.georef.frame, MetricFrame::Projected { metres_per_unit } if metres_per_unit == 1.0));
    assert!((map.georef.metres_per_pixel() - 4.0014).abs() < 1e-3);
    let b = map.georef.bounds();
    assert!((b.width_m() - 1280.4).abs() < 0.1 && (b.height_m() - 1280.5).abs() < 0.1);
    let p = b.centre();
    let ll = map.georef.to_wgs84(&[p]).unwrap()[0];
    assert!((38.95..39.0).contains(&ll.lat_deg) && (-77.0..-76.95).contains(&ll.lon_deg), "{ll:?}");
    let back = map.georef.from_wgs84(&[ll]).unwrap()[0];
    assert!(back.distance_to(p) < 1e-3, "{back:?} vs {p:?}");
}

#[test]
fn band_four_tagged_alpha_is_never_used() {
    let dir = tempdir().unwrap();
    let path = dir.path().join("rgba.tif");
    write_tiff(&path, 64, 4, Some([500000.0, 1.0, 0.0, 4300000.0, 0.0, -1.0]), Some(32618), |b, _, _| {
        [10, 20, 30, 0][b - 1]
    });
    let map = Orthophoto::open(&path, &OpenOptions::default()).unwrap();
    assert!(all_rgb(&map).chunks(3).all(|px| px == [10, 20, 30]));
}

#[test]
fn geographic_raster_gets_a_local_metric_frame() {
    let dir = tempdir().unwrap();
    let path = dir.path().join("wgs84.tif");
    // 400 px of 0.0001 deg (about 11.1 m x 8.6 m each), centred on (39.0, -77.0).
    let t = [-77.02, 0.0001, 0.0, 39.02, 0.0, -0.0001];
    write_tiff(&path, 400, 3, Some(t), Some(4326), |b, c, r| ((c + r * b) % 251) as u8);
    let map = Orthophoto::open(&path, &OpenOptions::default()).unwrap();
    let MetricFrame::LocalTangent { lat0_deg, lon0_deg } = map.georef.frame else { panic!("{:?}", map.georef.frame) };
    assert!((lat0_deg - 39.0).abs() < 1e-9 && (lon0_deg + 77.0).abs() < 1e-9);
    let b = map.georef.bounds();
    // 0.04 deg of latitude is 4448 m; of longitude at 39 deg, 3457 m.
    assert!((b.height_m() - 4447.8).abs() < 1.0, "{b:?}");
    assert!((b.width_m() - 3456.6).abs() < 1.0, "{b:?}");
    let ll = map.georef.to_wgs84(&[MapPoint::new(0.0, 0.0)]).unwrap()[0];
    assert!((ll.lat_deg - 39.0).abs() < 1e-9 && (ll.lon_deg + 77.0).abs() < 1e-9, "{ll:?}");
    let back = map.georef.from_wgs84(&[LatLon { lat_deg: 39.01, lon_deg: -77.01 }]).unwrap()[0];
    assert!((back.y_m - 1111.95).abs() < 0.5 && (back.x_m + 864.2).abs() < 0.5, "{back:?}");
    let renderer = Renderer::new(&map);
    let pose = Pose { position: MapPoint::new(0.0, 0.0), altitude_m: 300.0, heading_deg: 30.0 };
    let (_, stats) = renderer.render(&Camera::paper(), &pose).unwrap();
    assert_eq!(stats.outside_pixels, 0);
}

#[test]
fn png_with_world_file_needs_a_crs_and_takes_one() {
    let dir = tempdir().unwrap();
    let path = dir.path().join("ortho.png");
    image::RgbImage::from_fn(200, 150, |x, y| image::Rgb([x as u8, y as u8, 7])).save(&path).unwrap();
    // World file: x size, rotation, rotation, y size, centre of the top-left pixel.
    std::fs::write(dir.path().join("ortho.pgw"), "0.5\n0\n0\n-0.5\n400000.25\n4299999.75\n").unwrap();
    let err = Orthophoto::open(&path, &OpenOptions::default()).unwrap_err();
    assert!(matches!(err, GeoError::NoCrs { .. }), "{err}");
    assert!(err.to_string().contains("--crs"));
    let options = OpenOptions::with_crs(Some("EPSG:32618".into()));
    let map = Orthophoto::open(&path, &options).unwrap();
    let b = map.georef.bounds();
    assert!((b.min_x_m - 400000.0).abs() < 1e-6 && (b.width_m() - 100.0).abs() < 1e-6, "{b:?}");
    assert!((b.height_m() - 75.0).abs() < 1e-6);
    assert_eq!(&all_rgb(&map)[..3], &[0, 0, 7]);
    let bad = OpenOptions::with_crs(Some("EPSG:999999".into()));
    assert!(matches!(Orthophoto::open(&path, &bad).unwrap_err(), GeoError::BadCrs { .. }));
}

#[test]
fn bad_rasters_are_refused_with_the_path_and_the_problem() {
    let dir = tempdir().unwrap();
    let missing = dir.path().join("missing.tif");
    let err = Orthophoto::open(&missing, &OpenOptions::default()).unwrap_err();
    assert!(matches!(err, GeoError::NotFound { .. }) && err.to_string().contains("missing.tif"));

    let corrupt = dir.path().join("corrupt.tif");
    std::fs::write(&corrupt, b"II*\0 this is not really a tiff").unwrap();
    let err = Orthophoto::open(&corrupt, &OpenOptions::default()).unwrap_err();
    assert!(matches!(err, GeoError::Open { .. }) && err.to_string().contains("corrupt.tif"), "{err}");

    let grey = dir.path().join("grey.tif");
    write_tiff(&grey, 32, 1, Some([0.0, 1.0, 0.0, 0.0, 0.0, -1.0]), Some(32618), |_, _, _| 9);
    let err = Orthophoto::open(&grey, &OpenOptions::default()).unwrap_err();
    assert!(matches!(err, GeoError::TooFewBands { bands: 1, .. }), "{err}");

    let no_crs = dir.path().join("no_crs.tif");
    write_tiff(&no_crs, 32, 3, Some([0.0, 1.0, 0.0, 0.0, 0.0, -1.0]), None, |_, _, _| 9);
    assert!(matches!(Orthophoto::open(&no_crs, &OpenOptions::default()).unwrap_err(), GeoError::NoCrs { .. }));

    let no_transform = dir.path().join("no_transform.tif");
    write_tiff(&no_transform, 32, 3, None, Some(32618), |_, _, _| 9);
    let err = Orthophoto::open(&no_transform, &OpenOptions::default()).unwrap_err();
    assert!(matches!(err, GeoError::NoGeotransform { .. }), "{err}");
}

#[test]
fn float_bands_read_by_windows_stretch_over_the_whole_band_as_in_memory() {
    // A float raster whose range lies in a corner that no single window of a view sees, with
    // a NaN: by windows the stretch still spans the whole band, so the bytes are the same.
    let dir = tempdir().unwrap();
    let path = dir.path().join("float.tif");
    let size = 600usize;
    let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = driver.create_with_band_type::<f32, _>(&path, size, size, 3).unwrap();
    ds.set_geo_transform(&[500000.0, 2.0, 0.0, 4300000.0, 0.0, -2.0]).unwrap();
    ds.set_spatial_ref(&SpatialRef::from_epsg(32618).unwrap()).unwrap();
    for b in 1..=3usize {
        let mut data: Vec<f32> = (0..size * size).map(|i| ((i % size) * b + i / size) as f32 * 0.37 - 40.0).collect();
        data[size * size - 1] = 9000.0;
        data[17] = f32::NAN;
        ds.rasterband(b).unwrap().write((0, 0), (size, size), &mut Buffer::new((size, size), data)).unwrap();
    }
    drop(ds);
    let held = Orthophoto::open(&path, &OpenOptions::default()).unwrap();
    let windowed = Orthophoto::open_by_windows(&path, &OpenOptions::default()).unwrap();
    assert!(held.pixels().in_memory() && !windowed.pixels().in_memory());
    assert_eq!(all_rgb(&held), all_rgb(&windowed));
    assert_eq!(all_rgb(&held)[size * size * 3 - 3..], [255, 255, 255]);
    let (a, b) = (Renderer::new(&held), Renderer::new(&windowed));
    let camera = Camera::paper();
    for (x, heading) in [(100.0, 0.0), (600.0, 33.0), (1190.0, -120.0)] {
        let pose =
            Pose { position: MapPoint::new(500000.0 + x, 4300000.0 - 700.0), altitude_m: 150.0, heading_deg: heading };
        assert!(a.render(&camera, &pose).unwrap().0.as_raw() == b.render(&camera, &pose).unwrap().0.as_raw());
    }
}
