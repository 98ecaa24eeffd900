//! The OpenPose adapter of `POST /v1/openpose`: an OpenPose per-frame JSON document
//! (`people[].pose_keypoints_2d`, flat x, y, c) in, the same document out with the poses
//! completed and `pose_keypoints_2d_imputed` (and, with a model that gives radii,
//! `pose_keypoints_2d_radius` and the document's `pose_keypoints_2d_radius_levels`) added;
//! every other field kept as it was.

use serde::Deserialize;
use serde_json::Value;

use crate::{
    core::{CompleteRequest, CompleteResponse, Core, Pose},
    error::Error,
    layout::{Keypoint, Layout},
};

/// Query of `POST /v1/openpose`. An unknown parameter is refused: a misspelt
/// `min_confidence` would otherwise silently leave the threshold at 0.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenPoseQuery {
    /// Layout of `pose_keypoints_2d` (default openpose18; OpenPose's default model is body25).
    layout: Option<String>,
    /// Missing-keypoint threshold (default 0).
    min_confidence: Option<String>,
}

impl OpenPoseQuery {
    /// The layout and the missing-keypoint threshold asked for (openpose18 and 0 when not
    /// given), checked here so that a frame without people is refused the same settings.
    pub fn settings(&self) -> Result<(Layout, f64), Error> {
        let layout = match self.layout.as_deref() {
            None | Some("") => Layout::Openpose18,
            Some(name) => Layout::parse(name).ok_or_else(|| {
                Error::invalid(
                    "layout",
                    format!("unknown layout {name:?}; expected openpose18, coco17 or body25"),
                )
            })?,
        };
        let min_confidence = match self.min_confidence.as_deref() {
            None | Some("") => 0.0,
            Some(s) => s.parse::<f64>().map_err(|_| {
                Error::invalid("min_confidence", format!("must be a number, got {s:?}"))
            })?,
        };
        crate::core::check_min_confidence(min_confidence)?;
        Ok((layout, min_confidence))
    }
}

/// Completes an OpenPose per-frame document in place: each person's `pose_keypoints_2d`
/// (flat x, y, c) is completed and `pose_keypoints_2d_imputed` added; every other field is
/// kept. Keypoint values that were not imputed are left exactly as they were in the JSON.
pub async fn complete_openpose(
    core: &Core,
    doc: &mut Value,
    layout: Layout,
    min_confidence: f64,
) -> Result<(), Error> {
    let Some(req) = openpose_request(doc, layout, min_confidence)? else {
        // A frame without people is a normal OpenPose output: nothing to complete.
        return Ok(());
    };
    let response = core.complete(&req).await.map_err(|e| match e {
        // Name the OpenPose field, not the internal one.
        Error::InvalidArgument { field, rule } => Error::InvalidArgument {
            field: openpose_field(&field),
            rule,
        },
        other => other,
    })?;
    merge_openpose(doc, response);
    Ok(())
}

/// Reads the poses of an OpenPose per-frame document (`people[].pose_keypoints_2d`, flat
/// x, y, c in `layout`) into a request, or `None` for a frame without people. Only the shape
/// is checked here (an object with a `people` array, `3 × layout.len()` numbers per person);
/// the values are checked by [`crate::core::validate`]. The first half of
/// [`complete_openpose`], public for the fuzz targets.
pub fn openpose_request(
    doc: &Value,
    layout: Layout,
    min_confidence: f64,
) -> Result<Option<CompleteRequest>, Error> {
    let Some(obj) = doc.as_object() else {
        return Err(Error::invalid(
            "body",
            "must be an OpenPose JSON object with a `people` array",
        ));
    };
    let Some(people) = obj.get("people").and_then(Value::as_array) else {
        return Err(Error::invalid(
            "people",
            "must be an array of people (OpenPose per-frame JSON)",
        ));
    };
    let k = layout.len();
    let mut poses = Vec::with_capacity(people.len());
    for (i, person) in people.iter().enumerate() {
        let field = format!("people[{i}].pose_keypoints_2d");
        let flat = person
            .get("pose_keypoints_2d")
            .and_then(Value::as_array)
            .ok_or_else(|| Error::invalid(&field, "must be an array of numbers x, y, c, ..."))?;
        if flat.len() != 3 * k {
            return Err(Error::invalid(
                &field,
                format!(
                    "layout {layout} needs {} numbers ({k} keypoints × 3), got {}",
                    3 * k,
                    flat.len()
                ),
            ));
        }
        let mut keypoints: Vec<Keypoint> = Vec::with_capacity(k);
        for j in 0..k {
            let mut v = [0.0; 3];
            for (a, slot) in v.iter_mut().enumerate() {
                *slot = flat[3 * j + a].as_f64().ok_or_else(|| {
                    Error::invalid(format!("{field}[{}]", 3 * j + a), "must be a number")
                })?;
            }
            keypoints.push(Some(v));
        }
        poses.push(Pose {
            keypoints,
            bbox: None,
        });
    }
    if poses.is_empty() {
        return Ok(None);
    }
    Ok(Some(CompleteRequest {
        layout,
        min_confidence,
        poses,
    }))
}

/// Writes the answer to [`openpose_request`]'s request back into the document: imputed
/// keypoints' x and y into `pose_keypoints_2d` and `pose_keypoints_2d_imputed` per person;
/// nothing else is touched. The second half of [`complete_openpose`], public for the fuzz
/// targets.
pub fn merge_openpose(doc: &mut Value, response: CompleteResponse) {
    let Some(people) = doc.get_mut("people").and_then(Value::as_array_mut) else {
        return;
    };
    for (person, done) in people.iter_mut().zip(response.poses) {
        if let Some(flat) = person
            .get_mut("pose_keypoints_2d")
            .and_then(Value::as_array_mut)
        {
            for (j, (kp, &imputed)) in done.keypoints.iter().zip(&done.imputed).enumerate() {
                if imputed
                    && let Some([x, y, _]) = kp
                    && let Some([fx, fy]) = flat.get_mut(3 * j..3 * j + 2)
                {
                    *fx = Value::from(*x);
                    *fy = Value::from(*y);
                }
            }
        }
        if let Some(p) = person.as_object_mut() {
            p.insert(
                "pose_keypoints_2d_imputed".into(),
                Value::from(done.imputed),
            );
            if let Some(radius) = &done.radius {
                // Flat like pose_keypoints_2d: per keypoint one value per radius level (the
                // answer's radius_levels), 0 where the keypoint was not imputed.
                let levels = response.radius_levels.as_ref().map_or(0, |l| l.len());
                let flat: Vec<Value> = radius
                    .iter()
                    .flat_map(|r| {
                        (0..levels).map(move |l| Value::from(r.map_or(0.0, |r| r.values[l])))
                    })
                    .collect();
                p.insert("pose_keypoints_2d_radius".into(), Value::from(flat));
            }
        }
    }
    if let (Some(levels), Some(obj)) = (&response.radius_levels, doc.as_object_mut()) {
        obj.insert(
            "pose_keypoints_2d_radius_levels".into(),
            Value::from(levels.to_vec()),
        );
    }
}

/// Maps `poses[i].keypoints[j][a]` to `people[i].pose_keypoints_2d[3j + a]`.
fn openpose_field(field: &str) -> String {
    let nums: Vec<usize> = field
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .filter_map(|s| s.parse().ok())
        .collect();
    match (field.starts_with("poses"), nums.as_slice()) {
        (true, [i]) => format!("people[{i}].pose_keypoints_2d"),
        (true, [i, j, a]) => format!("people[{i}].pose_keypoints_2d[{}]", 3 * j + a),
        (true, [i, j]) => format!("people[{i}].pose_keypoints_2d[{}]", 3 * j),
        _ if field == "poses" => "people".into(),
        _ => field.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn openpose_field_names() {
        assert_eq!(
            openpose_field("poses[2].keypoints"),
            "people[2].pose_keypoints_2d"
        );
        assert_eq!(
            openpose_field("poses[1].keypoints[4][1]"),
            "people[1].pose_keypoints_2d[13]"
        );
        assert_eq!(openpose_field("poses"), "people");
        assert_eq!(openpose_field("min_confidence"), "min_confidence");
    }
}
