//! SVG plots.
use crate::runner::Report;
/// An SVG of the report.
pub fn svg(_r: &Report) -> String { String::new() }
