//! What competes in a registration: labelled sets of putative correspondences. The geometry
//! set (FPFH) always runs; image-feature fusion adds keypoint sets and dense fused sets. Each
//! set gets its own robust estimates, all candidates meet in one selection, and results name
//! the winning set by its label.

use serde::{Deserialize, Serialize};

/// Which image feature is computed per view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ImageBackend {
    /// Weight-free local colour statistics over a 3-D neighbourhood seen through the image.
    Color,
    /// Weight-free 2-D keypoints (oriented FAST + steered BRIEF), matched between the views and
    /// lifted to 3-D: a correspondence set of their own.
    Keypoints,
    /// DINOv2 ViT-S/14 patch features (needs weights).
    Dinov2,
    /// Stable Diffusion UNet decoder features (needs weights).
    Sd,
    /// ALIKE dense descriptors, trained (needs the authors' weights).
    Alike,
    /// XFeat 1/8-resolution descriptors, trained (needs the ONNX export of the authors' weights).
    Xfeat,
}

/// How a dense image feature is combined with FPFH.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum FusionStrategy {
    /// [w * normalised FPFH ; (1 - w) * PCA_k(image feature)], then the usual matching.
    Concat,
    /// Per-modality dual-softmax match probabilities combined by a noisy-AND.
    #[serde(alias = "noisy-and")]
    NoisyAnd,
    /// No dense fusion (keypoint sets still run when asked for).
    None,
}

crate::choice_names!(ImageBackend => "image feature backend", FusionStrategy => "fusion strategy");

/// The label of a match set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MatchSetLabel {
    /// FPFH nearest neighbours.
    Geometry,
    /// Lifted 2-D keypoint matches.
    Keypoints,
    /// A dense image feature fused with FPFH by `strategy`. `backend` is named only when several
    /// dense backends ran: labels must be unique within a registration, and a single backend's
    /// set keeps its short name (`noisy_and`, `concat`).
    Fused { strategy: FusionStrategy, backend: Option<ImageBackend> },
}

impl std::fmt::Display for MatchSetLabel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MatchSetLabel::Geometry => f.write_str("geometry"),
            MatchSetLabel::Keypoints => f.write_str("keypoints"),
            MatchSetLabel::Fused { strategy, backend: None } => write!(f, "{strategy}"),
            MatchSetLabel::Fused { strategy, backend: Some(b) } => write!(f, "{b}+{strategy}"),
        }
    }
}

impl Serialize for MatchSetLabel {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl std::str::FromStr for MatchSetLabel {
    type Err = String;
    /// The inverse of `Display`: "geometry", "keypoints", "noisy_and", "dinov2+concat".
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "geometry" => MatchSetLabel::Geometry,
            "keypoints" => MatchSetLabel::Keypoints,
            _ => match s.split_once('+') {
                Some((b, strategy)) => {
                    MatchSetLabel::Fused { strategy: strategy.parse()?, backend: Some(b.parse()?) }
                }
                None => MatchSetLabel::Fused { strategy: s.parse()?, backend: None },
            },
        })
    }
}

impl<'de> Deserialize<'de> for MatchSetLabel {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_are_unique_and_short_for_one_backend() {
        let mut labels = vec![MatchSetLabel::Geometry.to_string(), MatchSetLabel::Keypoints.to_string()];
        for b in [
            ImageBackend::Color,
            ImageBackend::Dinov2,
            ImageBackend::Sd,
            ImageBackend::Alike,
            ImageBackend::Xfeat,
        ] {
            for strategy in [FusionStrategy::Concat, FusionStrategy::NoisyAnd] {
                labels.push(MatchSetLabel::Fused { strategy, backend: Some(b) }.to_string());
            }
        }
        let n = labels.len();
        labels.sort();
        labels.dedup();
        assert_eq!(labels.len(), n, "{labels:?}");
        let one = MatchSetLabel::Fused { strategy: FusionStrategy::NoisyAnd, backend: None };
        assert_eq!(one.to_string(), "noisy_and");
        assert_eq!(
            MatchSetLabel::Fused { strategy: FusionStrategy::Concat, backend: Some(ImageBackend::Dinov2) }
                .to_string(),
            "dinov2+concat"
        );
        assert_eq!("noisy-and".parse::<FusionStrategy>().unwrap(), FusionStrategy::NoisyAnd);
    }
}
