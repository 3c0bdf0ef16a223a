//! One pair's line of a results file, as `shared/bench/score.py` reads it: written alike by
//! `gpcr eval` (registered here) and `gpcr submit` (registered by a server), so the two can be
//! scored, compared and resumed the same way.

use gpcr::register::result::RegistrationResult;
use serde_json::{Value, json};

/// The line of a registered pair: the transform and its verdict, with what the scorer and a
/// reader comparing runs need (`seconds` is the registration's own time, loading excluded).
pub fn registered(id: &str, r: &RegistrationResult, generation: Value) -> Value {
    json!({
        "id": id,
        "transform": r.transform,
        "seconds": r.timings.total,
        "success": r.success,
        "reason": r.reason,
        "estimator": r.estimator,
        "match_set": r.match_set,
        "fusion": r.fusion,
        "inliers": r.inliers,
        "fitness": r.fitness,
        "visibility": r.visibility,
        "best_view_visibility": r.best_view_visibility,
        "voxel": r.voxel.voxel,
        "refinement": r.refinement,
        "seed": r.seed,
        "estimation_rounds": r.estimation_rounds,
        "timings": r.timings,
        "candidates": r.candidates,
        "generation": generation,
    })
}

/// The line of a pair that could not be registered: the scorer counts it as a failure.
pub fn failed(id: &str, code: &str, message: &str) -> Value {
    json!({"id": id, "error": message, "code": code})
}

/// Whether a line read back from a results file holds a registration (not an error).
pub fn is_registered(line: &Value) -> bool {
    line.get("transform").is_some() && line.get("error").is_none_or(Value::is_null)
}
