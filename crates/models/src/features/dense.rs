//! What a dense image-feature backend is: a view in, a feature map out. The weight-free
//! backends implement it in their own files, the trained ones on their loaded networks; the
//! table of backends (`backends.rs`) says which is which and how each loads.

use super::lift::{FeatureMap, View};
use crate::error::Result;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A backend that turns a view into a dense feature map.
pub trait DenseBackend: Sync {
    /// `voxel` is the registration's voxel size (metres), for backends with metric windows.
    /// `at` holds the pixels the map will be sampled at: a backend that pays per cell may
    /// describe only the cells those samples read and leave the rest invalid.
    fn feature_map(&self, view: &View, voxel: f32, at: &[(f64, f64)]) -> Result<FeatureMap>;
}

/// A loaded model is shared by every registration: the shared handle is the backend.
impl<T: DenseBackend + Send + ?Sized> DenseBackend for Arc<T> {
    fn feature_map(&self, view: &View, voxel: f32, at: &[(f64, f64)]) -> Result<FeatureMap> {
        (**self).feature_map(view, voxel, at)
    }
}

/// A trained backend, loaded from its weights, that says what it is for `/v1/models`.
pub trait LoadedFeatures: DenseBackend + Send {
    fn loaded(&self) -> &LoadedFrom;
}

/// Where a trained backend's weights came from and where it runs.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadedFrom {
    /// The file or folder read.
    pub path: PathBuf,
    /// Tensor elements in the weights.
    pub parameters: usize,
    /// `cpu`, `cuda:N`.
    pub device: String,
    /// The precision it computes in.
    pub dtype: &'static str,
}

/// What a row's loader is given: where the weights are, the variant chosen (the table's default
/// when unset), and where to run.
pub struct LoadRequest<'a> {
    pub path: &'a Path,
    pub variant: Option<&'a str>,
    pub device: &'a candle_core::Device,
    pub dtype: candle_core::DType,
}

/// A trained network and where it came from: what each row's loader returns.
pub struct Loaded<T> {
    pub net: T,
    pub from: LoadedFrom,
}

impl<T: DenseBackend + Send + 'static> Loaded<T> {
    /// `net`, read from `path` with `parameters`, placed as `(device, dtype)`, shared.
    pub fn shared(
        net: T,
        path: &Path,
        parameters: usize,
        placed: (String, &'static str),
    ) -> Arc<dyn LoadedFeatures> {
        let (device, dtype) = placed;
        Arc::new(Loaded { net, from: LoadedFrom { path: path.to_path_buf(), parameters, device, dtype } })
    }
}

impl<T: DenseBackend + Send> DenseBackend for Loaded<T> {
    fn feature_map(&self, view: &View, voxel: f32, at: &[(f64, f64)]) -> Result<FeatureMap> {
        self.net.feature_map(view, voxel, at)
    }
}

impl<T: DenseBackend + Send> LoadedFeatures for Loaded<T> {
    fn loaded(&self) -> &LoadedFrom {
        &self.from
    }
}
