//! Per-leg landing figures for people: how early or late each touch-down was reported
//! against its transfer's planned end, against the landing tolerance in force.

use wavecrab_messages::{Health, LandingHistogram, LANDING_EDGES_MM};

/// Bin labels of [`LANDING_EDGES_MM`], mm of descent (positive: early).
fn bin_label(k: usize) -> String {
    let e = &LANDING_EDGES_MM;
    if k == 0 {
        format!("<{}", e[0])
    } else if k == e.len() {
        format!(">={}", e[k - 1])
    } else {
        format!("{}..{}", e[k - 1], e[k])
    }
}

/// One line per leg that landed: counts, the earliest on-time landing and its margin to the
/// tolerance, the latest landing, and the non-empty bins. `h` is the coordinator's health.
pub(crate) fn lines(h: &Health, legs: usize) -> Vec<String> {
    let tol = h.landing_tolerance_mm;
    let ms = |mm: f64| {
        if h.vz_mm_s > 0.0 {
            mm / h.vz_mm_s * 1e3
        } else {
            f64::NAN
        }
    };
    let mut out = Vec::new();
    for (i, l) in h.landings.iter().enumerate().take(legs) {
        if l.total() == 0 {
            continue;
        }
        out.push(format!("leg {}: {}", i + 1, line(l, tol, &ms)));
    }
    out
}

fn line(l: &LandingHistogram, tol: f64, ms: &dyn Fn(f64) -> f64) -> String {
    let mut s = format!("{} on time, {} early", l.on_time, l.early);
    if l.on_time_early_max_mm.is_finite() {
        let e = l.on_time_early_max_mm;
        s.push_str(&format!(
            "; earliest on time {e:+.4} mm ({:+.1} ms), margin {:.4} mm of the {tol:.4} mm tolerance",
            ms(e),
            tol - e
        ));
    }
    if l.late_max_mm.is_finite() {
        s.push_str(&format!("; latest {:.4} mm ({:.1} ms) after the planned end", l.late_max_mm, ms(l.late_max_mm)));
    }
    let bins: Vec<String> =
        l.counts.iter().enumerate().filter(|(_, c)| **c > 0).map(|(k, c)| format!("{}: {c}", bin_label(k))).collect();
    s.push_str(&format!("; mm early [{}]", bins.join(", ")));
    s
}
