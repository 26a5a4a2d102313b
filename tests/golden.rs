//! Golden files: the JSON report of each Section 7 scenario at 1 kHz, checked in under
//! `tests/golden/`. They were reviewed by hand against the paper's text and figures (see
//! `tests/golden/README.md`); a change to them is a change of behaviour to review, not to
//! regenerate blindly. Set `WAVECRAB_BLESS=1` to rewrite them after such a review.

use serde_json::Value;
use wavecrab_tests::simulate;

fn compare(path: &str, a: &Value, b: &Value, diffs: &mut Vec<String>) {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            if (x - y).abs() > 1e-6 * (1.0 + y.abs()) {
                diffs.push(format!("{path}: {x} != golden {y}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            if x.len() != y.len() {
                diffs.push(format!("{path}: {} items != golden {}", x.len(), y.len()));
            }
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                compare(&format!("{path}[{i}]"), p, q, diffs);
            }
        }
        (Value::Object(x), Value::Object(y)) => {
            for k in x.keys().chain(y.keys()) {
                match (x.get(k), y.get(k)) {
                    (Some(p), Some(q)) => compare(&format!("{path}.{k}"), p, q, diffs),
                    _ => diffs.push(format!("{path}.{k}: present on one side only")),
                }
            }
        }
        _ => {
            if a != b {
                diffs.push(format!("{path}: {a} != golden {b}"));
            }
        }
    }
}

fn check(name: &str) {
    let report = serde_json::to_value(simulate(name, 1000.0)).unwrap();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("golden").join(format!("{name}.json"));
    if std::env::var_os("WAVECRAB_BLESS").is_some() {
        std::fs::write(&path, serde_json::to_string_pretty(&report).unwrap() + "\n").unwrap();
        return;
    }
    let golden: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let mut diffs = Vec::new();
    compare("$", &report, &golden, &mut diffs);
    assert!(diffs.is_empty(), "{name} differs from {}:\n{}", path.display(), diffs.join("\n"));
}

#[test]
fn flat_matches_golden() {
    check("flat");
}

#[test]
fn hollows_matches_golden() {
    check("hollows");
}

#[test]
fn o_type_matches_golden() {
    check("o-type");
}
