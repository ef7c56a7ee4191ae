//! The three Parquet tables of a dataset (frames, routes, classes): their Arrow schemas,
//! writers and readers. Images live in the frames table as a struct column
//! `image: {bytes: binary, path: string}`, the layout Hugging Face `datasets` uses for its
//! `Image` feature, which pyarrow, pandas, polars and DuckDB read as a plain struct.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{BinaryBuilder, Float64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BinaryArray, Float64Array, Int32Array, Int64Array, ListArray, RecordBatch, StringArray,
    StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::{ArrowWriter, ProjectionMask};
use parquet::basic::Compression;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use super::manifest::{FileEntry, HashingWriter};
use super::{ClassRecord, DatasetError, FrameRecord, RouteRecord, Source, Split};
use crate::augment::Augmentation;
use crate::geo::{LatLon, MapPoint};

/// Rows per Parquet row group of the frames table (about 25-40 MB of PNG at 320x180).
pub const FRAMES_ROW_GROUP: usize = 128;

/// The Hugging Face `Image` feature's struct, field for field: `datasets` decodes the column
/// only when its Arrow field equals the feature's, which is nullable, as are its children. The writers
/// never leave them null, and the readers refuse a null.
fn image_fields() -> Fields {
    Fields::from(vec![Field::new("bytes", DataType::Binary, true), Field::new("path", DataType::Utf8, true)])
}

fn float_list() -> DataType {
    DataType::List(Arc::new(Field::new_list_field(DataType::Float64, true)))
}

fn string_list() -> DataType {
    DataType::List(Arc::new(Field::new_list_field(DataType::Utf8, true)))
}

/// Hugging Face `datasets` feature description, so `load_dataset("parquet", ...)` decodes
/// the image column as images.
fn huggingface_metadata(schema_fields: &[Field]) -> HashMap<String, String> {
    let features: serde_json::Map<String, serde_json::Value> = schema_fields
        .iter()
        .map(|f| {
            let feature = match f.data_type() {
                DataType::Struct(_) => serde_json::json!({"_type": "Image"}),
                DataType::Int32 => serde_json::json!({"dtype": "int32", "_type": "Value"}),
                DataType::Int64 => serde_json::json!({"dtype": "int64", "_type": "Value"}),
                DataType::Float64 => serde_json::json!({"dtype": "float64", "_type": "Value"}),
                _ => serde_json::json!({"dtype": "string", "_type": "Value"}),
            };
            (f.name().clone(), feature)
        })
        .collect();
    let info = serde_json::json!({"info": {"features": features}});
    HashMap::from([("huggingface".to_string(), info.to_string())])
}

/// Schema of the frames table (see `schemas/v1/frames.schema.json`).
pub fn frames_schema() -> SchemaRef {
    let fields = vec![
        Field::new("frame_id", DataType::Int64, false),
        Field::new("route_id", DataType::Int32, false),
        Field::new("frame_index", DataType::Int32, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("source", DataType::Utf8, false),
        Field::new("augmentation", DataType::Utf8, false),
        Field::new("x_m", DataType::Float64, false),
        Field::new("y_m", DataType::Float64, false),
        Field::new("lat_deg", DataType::Float64, false),
        Field::new("lon_deg", DataType::Float64, false),
        Field::new("altitude_m", DataType::Float64, false),
        Field::new("heading_deg", DataType::Float64, false),
        Field::new("speed_mps", DataType::Float64, false),
        Field::new("class_id", DataType::Int32, false),
        Field::new("next_class_id", DataType::Int32, false),
        Field::new("angle_sin", DataType::Float64, false),
        Field::new("angle_cos", DataType::Float64, false),
        Field::new("angle_deg", DataType::Float64, false),
        Field::new("dx_next_m", DataType::Float64, false),
        Field::new("dy_next_m", DataType::Float64, false),
        Field::new("outside_pixels", DataType::Int32, false),
        // Nullable like its children: `datasets` compares the whole field, nullability included.
        Field::new("image", DataType::Struct(image_fields()), true),
    ];
    let metadata = huggingface_metadata(&fields);
    Arc::new(Schema::new_with_metadata(fields, metadata))
}

/// Schema of the routes table (see `schemas/v1/routes.schema.json`).
pub fn routes_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("route_id", DataType::Int32, false),
        Field::new("base_route_id", DataType::Int32, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("source", DataType::Utf8, false),
        Field::new("augmentation", DataType::Utf8, false),
        Field::new("mode", DataType::Utf8, false),
        Field::new("start_x_m", DataType::Float64, false),
        Field::new("start_y_m", DataType::Float64, false),
        Field::new("end_x_m", DataType::Float64, false),
        Field::new("end_y_m", DataType::Float64, false),
        Field::new("altitude_m", DataType::Float64, false),
        Field::new("speed_mps", DataType::Float64, false),
        Field::new("capture_interval_s", DataType::Float64, false),
        Field::new("length_m", DataType::Float64, false),
        Field::new("frame_count", DataType::Int32, false),
        Field::new("first_frame_id", DataType::Int64, false),
        Field::new("plan_x_m", float_list(), false),
        Field::new("plan_y_m", float_list(), false),
        Field::new("source_files", string_list(), false),
        Field::new("source_sha256", string_list(), false),
    ]))
}

/// Schema of the classes table (see `schemas/v1/classes.schema.json`).
pub fn classes_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("class_id", DataType::Int32, false),
        Field::new("x_m", DataType::Float64, false),
        Field::new("y_m", DataType::Float64, false),
        Field::new("lat_deg", DataType::Float64, false),
        Field::new("lon_deg", DataType::Float64, false),
        Field::new("frame_count", DataType::Int64, false),
    ]))
}

fn writer_properties() -> WriterProperties {
    // PNG bytes are already compressed: no codec, no dictionary, no statistics on them.
    let image_bytes = ColumnPath::from(vec!["image".to_string(), "bytes".to_string()]);
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_column_compression(image_bytes.clone(), Compression::UNCOMPRESSED)
        .set_column_dictionary_enabled(image_bytes.clone(), false)
        .set_column_statistics_enabled(image_bytes, EnabledStatistics::None)
        .set_max_row_group_size(FRAMES_ROW_GROUP)
        .set_created_by(format!("uavnav {}", env!("CARGO_PKG_VERSION")))
        .build()
}

fn parquet_err(path: &Path) -> impl Fn(parquet::errors::ParquetError) -> DatasetError + '_ {
    move |e| DatasetError::Parquet { path: path.to_path_buf(), reason: e.to_string() }
}

fn arrow_err(path: &Path) -> impl Fn(arrow_schema::ArrowError) -> DatasetError + '_ {
    move |e| DatasetError::Parquet { path: path.to_path_buf(), reason: e.to_string() }
}

/// A Parquet file being written batch by batch, hashed as it is written.
pub struct TableWriter {
    path: PathBuf,
    // No BufWriter: the Parquet writer buffers internally and writes whole pages.
    writer: ArrowWriter<HashingWriter<File>>,
    rows: u64,
}

impl TableWriter {
    /// Creates `path` for a table of `schema`.
    ///
    /// # Errors
    /// The file cannot be created.
    pub fn create(path: &Path, schema: SchemaRef) -> Result<TableWriter, DatasetError> {
        let file = File::create(path).map_err(DatasetError::io(path))?;
        let sink = HashingWriter::new(file);
        let writer = ArrowWriter::try_new(sink, schema, Some(writer_properties())).map_err(parquet_err(path))?;
        Ok(TableWriter { path: path.to_path_buf(), writer, rows: 0 })
    }

    /// Appends a batch.
    ///
    /// # Errors
    /// Schema mismatch or I/O failure.
    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), DatasetError> {
        self.writer.write(batch).map_err(parquet_err(&self.path))?;
        self.rows += batch.num_rows() as u64;
        Ok(())
    }

    /// Finishes the file (footer, flush, fsync) and returns its manifest entry.
    ///
    /// # Errors
    /// I/O failure.
    pub fn close(self) -> Result<FileEntry, DatasetError> {
        let path = self.path;
        let sink = self.writer.into_inner().map_err(parquet_err(&path))?;
        let (file, sha256, bytes) = sink.finish();
        file.sync_all().map_err(DatasetError::io(&path))?;
        Ok(FileEntry { sha256, bytes, rows: Some(self.rows) })
    }
}

/// The frames table being written: one file per split in `dir` ([`super::frames_file`]), each
/// created at its split's first row, so a split without frames has no file.
pub struct SplitWriters {
    dir: PathBuf,
    writers: Vec<(Split, TableWriter)>,
}

impl SplitWriters {
    pub fn new(dir: &Path) -> SplitWriters {
        SplitWriters { dir: dir.to_path_buf(), writers: Vec::new() }
    }

    /// Appends a frames batch; `splits` holds the split of each row.
    ///
    /// # Errors
    /// Schema mismatch, I/O failure.
    pub fn write(&mut self, batch: &RecordBatch, splits: &[Split]) -> Result<(), DatasetError> {
        for split in Split::ALL {
            let keep: Vec<bool> = splits.iter().map(|s| *s == split).collect();
            let rows = keep.iter().filter(|k| **k).count();
            if rows == 0 {
                continue;
            }
            let path = self.dir.join(super::frames_file(split));
            let part = if rows == batch.num_rows() {
                batch.clone()
            } else {
                arrow_select::filter::filter_record_batch(batch, &arrow_array::BooleanArray::from(keep))
                    .map_err(arrow_err(&path))?
            };
            let index = match self.writers.iter().position(|(s, _)| *s == split) {
                Some(i) => i,
                None => {
                    self.writers.push((split, TableWriter::create(&path, frames_schema())?));
                    self.writers.len() - 1
                }
            };
            self.writers[index].1.write(&part)?;
        }
        Ok(())
    }

    /// Appends frames and their encoded images, each to its split's file.
    ///
    /// # Errors
    /// As [`SplitWriters::write`].
    pub fn write_records(&mut self, records: &[FrameRecord], images: &[Vec<u8>]) -> Result<(), DatasetError> {
        let path = self.dir.join(super::frames_file(records.first().map_or(Split::Train, |r| r.split)));
        let batch = frames_batch(records, images).map_err(arrow_err(&path))?;
        let splits: Vec<Split> = records.iter().map(|r| r.split).collect();
        self.write(&batch, &splits)
    }

    /// Finishes every file; their manifest entries by file name.
    ///
    /// # Errors
    /// I/O failure.
    pub fn close(self) -> Result<BTreeMap<String, FileEntry>, DatasetError> {
        let mut entries = BTreeMap::new();
        for (split, writer) in self.writers {
            entries.insert(super::frames_file(split), writer.close()?);
        }
        Ok(entries)
    }
}

/// A frames batch of records and their encoded PNG images.
///
/// # Errors
/// Mismatched lengths.
pub fn frames_batch(records: &[FrameRecord], images: &[Vec<u8>]) -> Result<RecordBatch, arrow_schema::ArrowError> {
    if records.len() != images.len() {
        return Err(arrow_schema::ArrowError::InvalidArgumentError(format!(
            "{} records but {} images",
            records.len(),
            images.len()
        )));
    }
    let f64s = |f: fn(&FrameRecord) -> f64| Arc::new(Float64Array::from_iter_values(records.iter().map(f))) as ArrayRef;
    let i32s = |f: fn(&FrameRecord) -> i32| Arc::new(Int32Array::from_iter_values(records.iter().map(f))) as ArrayRef;
    let strs = |f: fn(&FrameRecord) -> &'static str| {
        Arc::new(StringArray::from_iter_values(records.iter().map(f))) as ArrayRef
    };
    let image = StructArray::new(
        image_fields(),
        vec![
            Arc::new(binary_array(images)) as ArrayRef,
            Arc::new(StringArray::from_iter_values(records.iter().map(|r| r.image_path()))) as ArrayRef,
        ],
        None,
    );
    RecordBatch::try_new(
        frames_schema(),
        vec![
            Arc::new(Int64Array::from_iter_values(records.iter().map(|r| r.frame_id))),
            i32s(|r| r.route_id),
            i32s(|r| r.frame_index),
            strs(|r| r.split.as_str()),
            strs(|r| r.source.as_str()),
            strs(|r| r.augmentation.as_str()),
            f64s(|r| r.position.x_m),
            f64s(|r| r.position.y_m),
            f64s(|r| r.lat_lon.lat_deg),
            f64s(|r| r.lat_lon.lon_deg),
            f64s(|r| r.altitude_m),
            f64s(|r| r.heading_deg),
            f64s(|r| r.speed_mps),
            i32s(|r| r.class_id),
            i32s(|r| r.next_class_id),
            f64s(|r| r.angle_sin),
            f64s(|r| r.angle_cos),
            f64s(|r| r.angle_deg),
            f64s(|r| r.dx_next_m),
            f64s(|r| r.dy_next_m),
            i32s(|r| r.outside_pixels),
            Arc::new(image),
        ],
    )
}

/// A binary array built in one exactly-sized allocation (no regrowth copies of ~35 MB).
fn binary_array(values: &[Vec<u8>]) -> BinaryArray {
    let total = values.iter().map(Vec::len).sum();
    let mut builder = BinaryBuilder::with_capacity(values.len(), total);
    for v in values {
        builder.append_value(v);
    }
    builder.finish()
}

fn routes_batch(routes: &[RouteRecord]) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let f64s = |f: fn(&RouteRecord) -> f64| Arc::new(Float64Array::from_iter_values(routes.iter().map(f))) as ArrayRef;
    let strs = |f: fn(&RouteRecord) -> &str| Arc::new(StringArray::from_iter_values(routes.iter().map(f))) as ArrayRef;
    let floats = |f: fn(&MapPoint) -> f64| {
        let mut builder = ListBuilder::new(Float64Builder::new());
        for r in routes {
            builder.values().append_slice(&r.plan.iter().map(f).collect::<Vec<_>>());
            builder.append(true);
        }
        Arc::new(builder.finish()) as ArrayRef
    };
    let strings = |f: fn(&RouteRecord) -> &Vec<String>| {
        let mut builder = ListBuilder::new(StringBuilder::new());
        for r in routes {
            for s in f(r) {
                builder.values().append_value(s);
            }
            builder.append(true);
        }
        Arc::new(builder.finish()) as ArrayRef
    };
    RecordBatch::try_new(
        routes_schema(),
        vec![
            Arc::new(Int32Array::from_iter_values(routes.iter().map(|r| r.route_id))),
            Arc::new(Int32Array::from_iter_values(routes.iter().map(|r| r.base_route_id))),
            strs(|r| r.split.as_str()),
            strs(|r| r.source.as_str()),
            strs(|r| r.augmentation.as_str()),
            strs(|r| r.mode.as_str()),
            f64s(|r| r.start.x_m),
            f64s(|r| r.start.y_m),
            f64s(|r| r.end.x_m),
            f64s(|r| r.end.y_m),
            f64s(|r| r.altitude_m),
            f64s(|r| r.speed_mps),
            f64s(|r| r.capture_interval_s),
            f64s(|r| r.length_m),
            Arc::new(Int32Array::from_iter_values(routes.iter().map(|r| r.frame_count))),
            Arc::new(Int64Array::from_iter_values(routes.iter().map(|r| r.first_frame_id))),
            floats(|p| p.x_m),
            floats(|p| p.y_m),
            strings(|r| &r.source_files),
            strings(|r| &r.source_sha256),
        ],
    )
}

fn classes_batch(classes: &[ClassRecord]) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let f64s = |f: fn(&ClassRecord) -> f64| Arc::new(Float64Array::from_iter_values(classes.iter().map(f))) as ArrayRef;
    RecordBatch::try_new(
        classes_schema(),
        vec![
            Arc::new(Int32Array::from_iter_values(classes.iter().map(|c| c.class_id))),
            f64s(|c| c.centroid.x_m),
            f64s(|c| c.centroid.y_m),
            f64s(|c| c.lat_lon.lat_deg),
            f64s(|c| c.lat_lon.lon_deg),
            Arc::new(Int64Array::from_iter_values(classes.iter().map(|c| c.frame_count))),
        ],
    )
}

/// Writes the routes table.
///
/// # Errors
/// I/O or Parquet failure.
pub fn write_routes(path: &Path, routes: &[RouteRecord]) -> Result<FileEntry, DatasetError> {
    let mut writer = TableWriter::create(path, routes_schema())?;
    writer.write(&routes_batch(routes).map_err(arrow_err(path))?)?;
    writer.close()
}

/// Writes the classes table.
///
/// # Errors
/// I/O or Parquet failure.
pub fn write_classes(path: &Path, classes: &[ClassRecord]) -> Result<FileEntry, DatasetError> {
    let mut writer = TableWriter::create(path, classes_schema())?;
    writer.write(&classes_batch(classes).map_err(arrow_err(path))?)?;
    writer.close()
}

/// Opens a Parquet file for batch reading, optionally keeping only some top-level columns.
///
/// # Errors
/// Missing file, not Parquet, truncated footer, unknown column.
pub fn open_reader(
    path: &Path,
    columns: Option<&[&str]>,
) -> Result<parquet::arrow::arrow_reader::ParquetRecordBatchReader, DatasetError> {
    let file = File::open(path).map_err(DatasetError::io(path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(parquet_err(path))?;
    let builder = match columns {
        Some(names) => {
            let schema = builder.schema().clone();
            let mut roots = Vec::with_capacity(names.len());
            for name in names {
                let index = schema.index_of(name).map_err(|_| DatasetError::Invalid {
                    path: path.to_path_buf(),
                    reason: format!("column `{name}` is missing"),
                })?;
                roots.push(index);
            }
            let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
            builder.with_projection(mask)
        }
        None => builder,
    };
    builder.with_batch_size(FRAMES_ROW_GROUP).build().map_err(parquet_err(path))
}

/// Arrow schema of a Parquet file, as its writer stored it.
///
/// # Errors
/// Missing file, not Parquet, truncated footer.
pub fn file_schema(path: &Path) -> Result<SchemaRef, DatasetError> {
    let file = File::open(path).map_err(DatasetError::io(path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(parquet_err(path))?;
    Ok(builder.schema().clone())
}

/// Row count from a Parquet file's footer.
///
/// # Errors
/// Missing file, not Parquet, truncated footer.
pub fn row_count(path: &Path) -> Result<u64, DatasetError> {
    let file = File::open(path).map_err(DatasetError::io(path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(parquet_err(path))?;
    Ok(builder.metadata().file_metadata().num_rows().max(0) as u64)
}

/// Typed column access with errors that name the file and column.
pub struct Columns<'a> {
    path: &'a Path,
    batch: &'a RecordBatch,
}

impl<'a> Columns<'a> {
    pub fn new(path: &'a Path, batch: &'a RecordBatch) -> Columns<'a> {
        Columns { path, batch }
    }

    fn column<T: 'static>(&self, name: &str) -> Result<&'a T, DatasetError> {
        let column = self.batch.column_by_name(name).ok_or_else(|| DatasetError::Invalid {
            path: self.path.to_path_buf(),
            reason: format!("column `{name}` is missing"),
        })?;
        if column.null_count() > 0 {
            return Err(DatasetError::Invalid {
                path: self.path.to_path_buf(),
                reason: format!("column `{name}` has {} null value(s)", column.null_count()),
            });
        }
        column.as_any().downcast_ref::<T>().ok_or_else(|| DatasetError::Invalid {
            path: self.path.to_path_buf(),
            reason: format!("column `{name}` has type {}, not the schema's", column.data_type()),
        })
    }

    pub fn f64(&self, name: &str) -> Result<&'a Float64Array, DatasetError> {
        self.column(name)
    }
    pub fn i32(&self, name: &str) -> Result<&'a Int32Array, DatasetError> {
        self.column(name)
    }
    pub fn i64(&self, name: &str) -> Result<&'a Int64Array, DatasetError> {
        self.column(name)
    }
    pub fn str(&self, name: &str) -> Result<&'a StringArray, DatasetError> {
        self.column(name)
    }
    pub fn list(&self, name: &str) -> Result<&'a ListArray, DatasetError> {
        self.column(name)
    }

    /// The PNG bytes of the image struct column.
    pub fn image_bytes(&self) -> Result<&'a BinaryArray, DatasetError> {
        let image: &StructArray = self.column("image")?;
        let bytes =
            image.column_by_name("bytes").and_then(|c| c.as_any().downcast_ref::<BinaryArray>()).ok_or_else(|| {
                DatasetError::Invalid {
                    path: self.path.to_path_buf(),
                    reason: "column `image.bytes` is missing".into(),
                }
            })?;
        // The struct's children are nullable (the Hugging Face layout); a frame without its
        // picture is not a frame.
        if let Some(row) = (0..bytes.len()).find(|&i| bytes.is_null(i) || image.is_null(i)) {
            return Err(DatasetError::Invalid {
                path: self.path.to_path_buf(),
                reason: format!("row {row}: column `image.bytes` is null"),
            });
        }
        Ok(bytes)
    }

    fn invalid(&self, row: usize, column: &str, value: &str) -> DatasetError {
        DatasetError::Invalid {
            path: self.path.to_path_buf(),
            reason: format!("row {row}: column `{column}` has unknown value `{value}`"),
        }
    }

    fn split(&self, row: usize) -> Result<Split, DatasetError> {
        let v = self.str("split")?.value(row);
        Split::parse(v).ok_or_else(|| self.invalid(row, "split", v))
    }
    fn source(&self, row: usize) -> Result<Source, DatasetError> {
        let v = self.str("source")?.value(row);
        Source::parse(v).ok_or_else(|| self.invalid(row, "source", v))
    }
    fn augmentation(&self, row: usize) -> Result<Augmentation, DatasetError> {
        let v = self.str("augmentation")?.value(row);
        Augmentation::parse(v).ok_or_else(|| self.invalid(row, "augmentation", v))
    }
}

/// Frame records of a batch (every column but the image).
///
/// # Errors
/// Missing or mistyped columns, unknown enum values.
pub fn frame_records(path: &Path, batch: &RecordBatch) -> Result<Vec<FrameRecord>, DatasetError> {
    let c = Columns::new(path, batch);
    let (frame_id, route_id, frame_index) = (c.i64("frame_id")?, c.i32("route_id")?, c.i32("frame_index")?);
    let (x, y, lat, lon) = (c.f64("x_m")?, c.f64("y_m")?, c.f64("lat_deg")?, c.f64("lon_deg")?);
    let (altitude, heading, speed) = (c.f64("altitude_m")?, c.f64("heading_deg")?, c.f64("speed_mps")?);
    let (class_id, next_class_id) = (c.i32("class_id")?, c.i32("next_class_id")?);
    let (sin, cos, angle) = (c.f64("angle_sin")?, c.f64("angle_cos")?, c.f64("angle_deg")?);
    let (dx, dy, outside) = (c.f64("dx_next_m")?, c.f64("dy_next_m")?, c.i32("outside_pixels")?);
    (0..batch.num_rows())
        .map(|i| {
            Ok(FrameRecord {
                frame_id: frame_id.value(i),
                route_id: route_id.value(i),
                frame_index: frame_index.value(i),
                split: c.split(i)?,
                source: c.source(i)?,
                augmentation: c.augmentation(i)?,
                position: MapPoint::new(x.value(i), y.value(i)),
                lat_lon: LatLon { lat_deg: lat.value(i), lon_deg: lon.value(i) },
                altitude_m: altitude.value(i),
                heading_deg: heading.value(i),
                speed_mps: speed.value(i),
                class_id: class_id.value(i),
                next_class_id: next_class_id.value(i),
                angle_sin: sin.value(i),
                angle_cos: cos.value(i),
                angle_deg: angle.value(i),
                dx_next_m: dx.value(i),
                dy_next_m: dy.value(i),
                outside_pixels: outside.value(i),
            })
        })
        .collect()
}

/// Column names of the frames table other than the image.
pub fn frame_metadata_columns() -> Vec<String> {
    frames_schema().fields().iter().map(|f| f.name().clone()).filter(|n| n != "image").collect()
}

/// All frame records of a frames table, without reading the images.
///
/// # Errors
/// As [`open_reader`] and [`frame_records`].
pub fn read_frame_records(path: &Path) -> Result<Vec<FrameRecord>, DatasetError> {
    let names = frame_metadata_columns();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let mut records = Vec::new();
    for batch in open_reader(path, Some(&names))? {
        let batch = batch.map_err(arrow_err(path))?;
        records.extend(frame_records(path, &batch)?);
    }
    Ok(records)
}

/// Every batch of the frames files `parts` ([`super::frame_parts`]) in order, with the file
/// it came from; a file that cannot be opened or read yields its error in turn.
pub fn frame_batches<'a>(
    parts: &'a [PathBuf],
    columns: Option<&'a [&'a str]>,
) -> impl Iterator<Item = Result<(&'a Path, RecordBatch), DatasetError>> + 'a {
    parts.iter().flat_map(move |path| -> Box<dyn Iterator<Item = Result<(&'a Path, RecordBatch), DatasetError>>> {
        match open_reader(path, columns) {
            Ok(reader) => {
                Box::new(reader.map(move |batch| batch.map(|b| (path.as_path(), b)).map_err(arrow_err(path))))
            }
            Err(e) => Box::new(std::iter::once(Err(e))),
        }
    })
}

/// All frame records of a dataset directory, every split, in frame-id order.
///
/// # Errors
/// As [`super::frame_parts`] and [`read_frame_records`].
pub fn read_frame_records_in(dir: &Path) -> Result<Vec<FrameRecord>, DatasetError> {
    let mut records = Vec::new();
    for part in super::frame_parts(dir)? {
        records.extend(read_frame_records(&part)?);
    }
    records.sort_by_key(|r| r.frame_id);
    Ok(records)
}

/// The permutation that puts `records` (read part after part) in frame-id order, or `None`
/// when they already are.
pub fn frame_id_order(records: &[FrameRecord]) -> Option<Vec<usize>> {
    if records.windows(2).all(|w| w[0].frame_id <= w[1].frame_id) {
        return None;
    }
    let mut order: Vec<usize> = (0..records.len()).collect();
    order.sort_by_key(|&i| records[i].frame_id);
    Some(order)
}

fn list_f64(list: &ListArray, row: usize) -> Vec<f64> {
    let values = list.value(row);
    values.as_any().downcast_ref::<Float64Array>().map(|a| a.values().to_vec()).unwrap_or_default()
}

fn list_str(list: &ListArray, row: usize) -> Vec<String> {
    let values = list.value(row);
    values
        .as_any()
        .downcast_ref::<StringArray>()
        .map(|a| a.iter().map(|s| s.unwrap_or_default().to_string()).collect())
        .unwrap_or_default()
}

/// The routes table.
///
/// # Errors
/// As [`open_reader`], plus missing or mistyped columns.
pub fn read_routes(path: &Path) -> Result<Vec<RouteRecord>, DatasetError> {
    let mut routes = Vec::new();
    for batch in open_reader(path, None)? {
        let batch = batch.map_err(arrow_err(path))?;
        let c = Columns::new(path, &batch);
        let (plan_x, plan_y) = (c.list("plan_x_m")?, c.list("plan_y_m")?);
        let (files, hashes) = (c.list("source_files")?, c.list("source_sha256")?);
        for i in 0..batch.num_rows() {
            let xs = list_f64(plan_x, i);
            let ys = list_f64(plan_y, i);
            routes.push(RouteRecord {
                route_id: c.i32("route_id")?.value(i),
                base_route_id: c.i32("base_route_id")?.value(i),
                split: c.split(i)?,
                source: c.source(i)?,
                augmentation: c.augmentation(i)?,
                mode: c.str("mode")?.value(i).to_string(),
                start: MapPoint::new(c.f64("start_x_m")?.value(i), c.f64("start_y_m")?.value(i)),
                end: MapPoint::new(c.f64("end_x_m")?.value(i), c.f64("end_y_m")?.value(i)),
                altitude_m: c.f64("altitude_m")?.value(i),
                speed_mps: c.f64("speed_mps")?.value(i),
                capture_interval_s: c.f64("capture_interval_s")?.value(i),
                length_m: c.f64("length_m")?.value(i),
                frame_count: c.i32("frame_count")?.value(i),
                first_frame_id: c.i64("first_frame_id")?.value(i),
                plan: xs.into_iter().zip(ys).map(|(x, y)| MapPoint::new(x, y)).collect(),
                source_files: list_str(files, i),
                source_sha256: list_str(hashes, i),
            });
        }
    }
    Ok(routes)
}

/// The classes table.
///
/// # Errors
/// As [`open_reader`], plus missing or mistyped columns.
pub fn read_classes(path: &Path) -> Result<Vec<ClassRecord>, DatasetError> {
    let mut classes = Vec::new();
    for batch in open_reader(path, None)? {
        let batch = batch.map_err(arrow_err(path))?;
        let c = Columns::new(path, &batch);
        for i in 0..batch.num_rows() {
            classes.push(ClassRecord {
                class_id: c.i32("class_id")?.value(i),
                centroid: MapPoint::new(c.f64("x_m")?.value(i), c.f64("y_m")?.value(i)),
                lat_lon: LatLon { lat_deg: c.f64("lat_deg")?.value(i), lon_deg: c.f64("lon_deg")?.value(i) },
                frame_count: c.i64("frame_count")?.value(i),
            });
        }
    }
    Ok(classes)
}

/// Replaces one string column of a batch with new values, one per row.
///
/// # Errors
/// Missing column or schema mismatch.
pub fn replace_string_column(
    batch: &RecordBatch,
    name: &str,
    values: impl Iterator<Item = &'static str>,
) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let index = batch.schema().index_of(name)?;
    let mut columns = batch.columns().to_vec();
    columns[index] = Arc::new(StringArray::from_iter_values(values));
    RecordBatch::try_new(batch.schema(), columns)
}
