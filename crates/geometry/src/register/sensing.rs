//! How each cloud was sensed: decided once per pair, here, from what the request and the files
//! state and, where they say nothing, from what the points show. Everything that depends on
//! where a sensor stood reads this decision: the normals' orientation, the free-space check and
//! search (their rays start at the sensor) and the refinement plan (single views get GICP).
//!
//! The same frames must get the same answer however they are packaged: a depth PNG with
//! intrinsics carries its camera; a PLY in camera coordinates does not, but its points are seen
//! from the origin without hiding one another (checked, not assumed: [`viewpoint`]); a frame a
//! SLAM system moved into its world has its sensor elsewhere, and the search finds it. Only a
//! cloud no single viewpoint explains (a fused model, a merged scan) is left without a sensor,
//! and then nothing depends on where its coordinate origin happens to be.

use super::free_space_check::Viewer;
use super::params::{RegistrationParams, Sensor};
use crate::camera::PosedCamera;
use crate::cloud::index::SpatialIndex;
use crate::cloud::normals::estimate_normals;
use crate::cloud::viewpoint::{self, Occlusion};
use crate::cloud::{PointCloud, centroid};
use serde::Serialize;

/// A viewpoint hides at most this fraction of a cloud's points (at the refinement resolution)
/// for the cloud to count as one view from it. 7-Scenes frames from their own sensor: 0.4-3.3 %;
/// from 13 cm away 4.1 %, from 0.3 m and more 6-17 % (`cloud::viewpoint`).
pub const SINGLE_VIEW_HIDDEN: f64 = 0.04;

/// ... and at most this fraction of its covered bins may be enclosed gaps (shadows seen from
/// beside the sensor).
pub const SINGLE_VIEW_GAPS: f64 = 0.06;

/// A fused cloud's best viewpoint serves the verdict's free-space contradiction check when it
/// hides at most this fraction of the points: 3DMatch fragments 4-11 %; a model seen from all
/// sides has no such viewpoint.
pub const BEST_VIEW_HIDDEN: f64 = 0.15;

/// How gpcr knows where a cloud's sensor stood.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum SensorEvidence {
    /// The cloud came with intrinsics (a depth image, or intrinsics given): a camera at its origin.
    Camera,
    /// The request's `viewpoint`.
    Stated,
    /// No camera given, and the points are in their sensor's frame: the origin sees every one
    /// of them (checked).
    SensorFrame,
    /// The sensor position recovered from the points: the origin is not where they were seen from.
    Recovered,
    /// `sensor = spherical`: a sweep around `viewpoint` (the origin by default).
    Spherical,
    /// No single viewpoint explains the points (a fused surface or merged scans).
    Unknown,
}

/// What the decision found for one cloud, reported with the result.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct CloudSensing {
    pub evidence: SensorEvidence,
    /// Where the sensor stood, in the cloud's own frame (`null` when unknown).
    pub origin: Option<[f64; 3]>,
    /// Fraction of the points hidden from the best viewpoint found behind the cloud's own
    /// surface, and enclosed gaps (`null` where nothing was measured: a camera or a statement).
    pub hidden: Option<f64>,
    pub gaps: Option<f64>,
}

/// Both clouds' sensing, with what the free-space checks and the normals use.
#[derive(Debug, Clone)]
pub struct Sensing {
    pub source: CloudSensing,
    pub target: CloudSensing,
    views: [View; 2],
    /// Where each cloud's normals face: its sensor, or for an unknown sensor the viewpoint that
    /// hides the fewest points (a place the surfaces were seen from, wherever the origin is).
    anchors: [[f32; 3]; 2],
}

/// What a cloud can be checked from.
#[derive(Debug, Clone, Copy)]
enum View {
    /// Its sensor: the free-space checks and search, and strong evidence.
    Sensor(Viewer),
    /// A cloud no single viewpoint explains but one nearly does (a fragment fused from a short
    /// camera path: 4-11 % hidden from its best viewpoint): a camera there. The space in front of
    /// its nearest surfaces was seen empty by the path, well enough to contradict a pose
    /// ([`Sensing::best_views`]), not to vouch for one.
    Best(Viewer),
    None,
}

impl View {
    fn sensor(self) -> Option<Viewer> {
        match self {
            View::Sensor(v) => Some(v),
            _ => None,
        }
    }

    fn any(self) -> Option<Viewer> {
        match self {
            View::Sensor(v) | View::Best(v) => Some(v),
            View::None => None,
        }
    }
}

impl Sensing {
    /// Both sensors when the free-space checks can use them.
    pub fn viewers(&self) -> Option<(Viewer, Viewer)> {
        Some((self.views[0].sensor()?, self.views[1].sensor()?))
    }

    /// Where the verdict may look for free-space contradictions when [`Self::viewers`] has none:
    /// each cloud's sensor or, for a fused one, its best viewpoint (at least one of them).
    pub fn best_views(&self) -> Option<(Viewer, Viewer)> {
        if self.viewers().is_some() {
            return None;
        }
        Some((self.views[0].any()?, self.views[1].any()?))
    }

    /// Where the source's (0) or target's (1) normals face.
    pub fn anchor(&self, which: usize) -> [f32; 3] {
        self.anchors[which]
    }

    #[cfg(test)]
    pub(crate) fn cameras_for_tests() -> Sensing {
        let k =
            crate::camera::Intrinsics { fx: 500.0, fy: 500.0, cx: 320.0, cy: 240.0, width: 640, height: 480 };
        let c = CloudSensing {
            evidence: SensorEvidence::Camera,
            origin: Some([0.0; 3]),
            hidden: None,
            gaps: None,
        };
        Sensing {
            source: c.clone(),
            target: c,
            views: [View::Sensor(Viewer::Pinhole(k)); 2],
            anchors: [[0.0; 3]; 2],
        }
    }

    #[cfg(test)]
    pub(crate) fn unknown_for_tests() -> Sensing {
        Sensing {
            source: unknown(None),
            target: unknown(None),
            views: [View::None; 2],
            anchors: [[0.0; 3]; 2],
        }
    }
}

/// Decide both clouds' sensing. `fine` are the clouds at the refinement resolution `spacing`
/// (what the free-space checks render), `p` the request's statements.
pub fn sense(
    clouds: (&PointCloud, &PointCloud),
    fine: (&[[f32; 3]], &[[f32; 3]]),
    spacing: f64,
    p: &RegistrationParams,
) -> Sensing {
    let ((s, sa, sv), (t, ta, tv)) =
        rayon::join(|| sense_one(clouds.0, fine.0, spacing, p), || sense_one(clouds.1, fine.1, spacing, p));
    Sensing { source: s, target: t, views: [sv, tv], anchors: [sa, ta] }
}

fn sense_one(
    cloud: &PointCloud,
    fine: &[[f32; 3]],
    spacing: f64,
    p: &RegistrationParams,
) -> (CloudSensing, [f32; 3], View) {
    let stated = |evidence, origin: [f32; 3], view| {
        let c = CloudSensing { evidence, origin: Some(origin.map(f64::from)), hidden: None, gaps: None };
        (c, origin, view)
    };
    // The request's statement first, then the file's (a PCD's VIEWPOINT).
    let viewpoint = p.viewpoint.or(cloud.viewpoint);
    if p.sensor == Sensor::Spherical {
        let origin = viewpoint.unwrap_or([0.0; 3]);
        return stated(SensorEvidence::Spherical, origin, View::Sensor(Viewer::Spherical { origin }));
    }
    if let Some(k) = cloud.camera {
        return stated(SensorEvidence::Camera, [0.0; 3], View::Sensor(Viewer::Pinhole(k)));
    }
    if fine.is_empty() {
        return (unknown(None), [0.0; 3], View::None);
    }
    // Normals for the incidence only: their sign does not matter here.
    let index = SpatialIndex::new(fine);
    let normals = estimate_normals(
        fine,
        &index,
        (p.normal_radius_factor as f64 * spacing) as f32,
        p.normal_max_nn,
        [0.0; 3],
    );
    let camera = |origin: [f64; 3], seen: &Occlusion| {
        // The check's pixels: about 0.7 point spacings at the median range, as the z-buffer of a
        // given camera at a quarter of its resolution is for a Kinect frame at 2.5 cm.
        let pixel = 0.7 * spacing / median_range(fine, origin).max(1e-6);
        Viewer::Posed(PosedCamera::fit(fine, origin, seen.axis, pixel))
    };
    let measured = |evidence, origin: [f64; 3], seen: &Occlusion| CloudSensing {
        evidence,
        origin: Some(origin),
        hidden: Some(seen.hidden),
        gaps: Some(seen.gaps),
    };
    if let Some(origin) = viewpoint {
        let o = origin.map(f64::from);
        return match viewpoint::self_occlusion(fine, &normals, o, spacing) {
            Some(seen) => {
                (measured(SensorEvidence::Stated, o, &seen), origin, View::Sensor(camera(o, &seen)))
            }
            None => stated(SensorEvidence::Stated, origin, View::None),
        };
    }
    if let Some(seen) = viewpoint::self_occlusion(fine, &normals, [0.0; 3], spacing)
        && single_view(&seen)
    {
        return (
            measured(SensorEvidence::SensorFrame, [0.0; 3], &seen),
            [0.0; 3],
            View::Sensor(camera([0.0; 3], &seen)),
        );
    }
    match viewpoint::recover(fine, &normals, spacing) {
        Some((o, seen)) if single_view(&seen) => (
            measured(SensorEvidence::Recovered, o, &seen),
            o.map(|x| x as f32),
            View::Sensor(camera(o, &seen)),
        ),
        Some((o, seen)) => {
            let mut c = unknown(Some(&seen));
            c.origin = None;
            let view =
                if seen.hidden <= BEST_VIEW_HIDDEN { View::Best(camera(o, &seen)) } else { View::None };
            (c, o.map(|x| x as f32), view)
        }
        None => (unknown(None), centroid(fine), View::None),
    }
}

fn single_view(seen: &Occlusion) -> bool {
    seen.hidden <= SINGLE_VIEW_HIDDEN && seen.gaps <= SINGLE_VIEW_GAPS
}

fn unknown(seen: Option<&Occlusion>) -> CloudSensing {
    CloudSensing {
        evidence: SensorEvidence::Unknown,
        origin: None,
        hidden: seen.map(|s| s.hidden),
        gaps: seen.map(|s| s.gaps),
    }
}

fn median_range(points: &[[f32; 3]], origin: [f64; 3]) -> f64 {
    let mut r: Vec<f64> = points
        .iter()
        .map(|p| {
            ((p[0] as f64 - origin[0]).powi(2)
                + (p[1] as f64 - origin[1]).powi(2)
                + (p[2] as f64 - origin[2]).powi(2))
            .sqrt()
        })
        .collect();
    let mid = r.len() / 2;
    *r.select_nth_unstable_by(mid, f64::total_cmp).1
}
