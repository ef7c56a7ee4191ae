//! V002: every table's Arrow schema is the published one of `schemas/`.

use crate::dataset::schema::differences;
use crate::validate::{Check, Context, Outcome};

pub struct SchemaConformance;

impl Check for SchemaConformance {
    fn code(&self) -> &'static str {
        "V002"
    }
    fn name(&self) -> &'static str {
        "schema"
    }
    fn run(&self, context: &Context) -> Outcome {
        let mut offenders = Vec::new();
        for (table, file, schema) in &context.schemas {
            let published = match table.published() {
                Ok(p) => p,
                Err(e) => {
                    offenders.push(format!("{}: published schema unreadable: {e}", table.name()));
                    continue;
                }
            };
            match schema {
                Err(e) => offenders.push(format!("{file}: {e}")),
                Ok(schema) => {
                    offenders.extend(differences(&published, schema).into_iter().map(|d| format!("{file}: {d}")))
                }
            }
        }
        for (loaded, name) in [
            (context.frames.as_ref().err(), "frames"),
            (context.routes.as_ref().err(), "routes"),
            (context.classes.as_ref().err(), "classes"),
        ] {
            if let Some(e) = loaded {
                offenders.push(format!("{name} table: {e}"));
            }
        }
        offenders.dedup();
        crate::validate::conclude(
            offenders,
            format!("{} table files match schemas/v1", context.schemas.len()),
            "schema problem(s)",
        )
    }
}
