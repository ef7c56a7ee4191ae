//! The versioned table schemas in `schemas/` (embedded at build time) and the comparison of a
//! Parquet file's Arrow schema against them. The JSON files are the published contract: field
//! names, types, nullability, units and meaning.

use arrow_schema::{DataType, Schema};
use serde::{Deserialize, Serialize};

/// Version of the dataset layout this build writes and validates. 1.1.0 splits the frames
/// table into one file per split and adds the dataset card; the table schemas are v1 still.
/// Readers also take a 1.0.0 dataset (one `frames.parquet`).
pub const SCHEMA_VERSION: &str = "1.1.0";

/// The tables of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Table {
    Frames,
    Routes,
    Classes,
}

impl Table {
    pub const ALL: [Table; 3] = [Table::Frames, Table::Routes, Table::Classes];

    pub fn name(&self) -> &'static str {
        match self {
            Table::Frames => "frames",
            Table::Routes => "routes",
            Table::Classes => "classes",
        }
    }

    /// The files that hold this table in a dataset directory (the frames table: one per split).
    ///
    /// # Errors
    /// As [`super::frame_parts`].
    pub fn files(&self, dir: &std::path::Path) -> Result<Vec<std::path::PathBuf>, super::DatasetError> {
        match self {
            Table::Frames => super::frame_parts(dir),
            Table::Routes => Ok(vec![dir.join(super::ROUTES_FILE)]),
            Table::Classes => Ok(vec![dir.join(super::CLASSES_FILE)]),
        }
    }

    fn embedded_json(&self) -> &'static str {
        match self {
            Table::Frames => include_str!("../../schemas/v1/frames.schema.json"),
            Table::Routes => include_str!("../../schemas/v1/routes.schema.json"),
            Table::Classes => include_str!("../../schemas/v1/classes.schema.json"),
        }
    }

    /// The published schema of this table.
    ///
    /// # Errors
    /// Only if the embedded file is malformed (a build defect, caught by the tests).
    pub fn published(&self) -> Result<TableSchema, serde_json::Error> {
        serde_json::from_str(self.embedded_json())
    }
}

/// A table's published schema.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableSchema {
    pub table: String,
    pub version: String,
    pub description: String,
    pub fields: Vec<FieldSpec>,
}

/// One field of a published schema.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldSpec {
    pub name: String,
    #[serde(rename = "type")]
    pub data_type: String,
    pub nullable: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unit: Option<String>,
    pub description: String,
}

/// The schema file's spelling of an Arrow type.
pub fn type_name(data_type: &DataType) -> String {
    match data_type {
        DataType::Int32 => "int32".into(),
        DataType::Int64 => "int64".into(),
        DataType::Float32 => "float32".into(),
        DataType::Float64 => "float64".into(),
        DataType::Utf8 => "string".into(),
        DataType::Binary => "binary".into(),
        DataType::List(item) => format!("list<{}>", type_name(item.data_type())),
        DataType::Struct(fields) => {
            let inner: Vec<String> =
                fields.iter().map(|f| format!("{}: {}", f.name(), type_name(f.data_type()))).collect();
            format!("struct<{}>", inner.join(", "))
        }
        other => format!("{other}"),
    }
}

/// Differences between an actual Arrow schema and the published one, one line each.
pub fn differences(published: &TableSchema, actual: &Schema) -> Vec<String> {
    let mut out = Vec::new();
    for spec in &published.fields {
        match actual.field_with_name(&spec.name) {
            Err(_) => out.push(format!("missing field `{}`", spec.name)),
            Ok(field) => {
                let got = type_name(field.data_type());
                if got != spec.data_type {
                    out.push(format!("field `{}` has type {got}, schema says {}", spec.name, spec.data_type));
                }
                if field.is_nullable() && !spec.nullable {
                    out.push(format!("field `{}` is nullable, schema says not", spec.name));
                }
            }
        }
    }
    for field in actual.fields() {
        if !published.fields.iter().any(|s| &s.name == field.name()) {
            out.push(format!("unexpected field `{}`", field.name()));
        }
    }
    let order: Vec<&String> = actual.fields().iter().map(|f| f.name()).collect();
    let want: Vec<&String> = published.fields.iter().map(|f| &f.name).collect();
    if out.is_empty() && order != want {
        out.push("fields are not in the schema's order".into());
    }
    out
}
