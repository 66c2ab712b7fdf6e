//! The `diagnose --html` page (filled in below).

use crate::diag::Diagnosis;

/// The whole page.
pub fn page(d: &Diagnosis) -> String {
    format!(
        "<!doctype html><html><body><pre>{}</pre></body></html>\n",
        serde_json::to_string_pretty(d).unwrap_or_default()
    )
}
