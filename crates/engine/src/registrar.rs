//! The use case: register one pair. [`Registrar::plan`] makes every decision and every check
//! up front (parameters, image source, which backends, whether to generate), so a request that
//! cannot be served is refused before any work; [`Registrar::generate`] makes the generated
//! image pairs of one or several plans in lockstep; [`Registrar::run`] executes a plan,
//! reporting progress and honouring cancel. `gpcr register`, `gpcr eval` and the server's
//! worker all go through here and decide nothing themselves.

mod plan;
mod run;

pub use plan::{BatchKey, GenerationPlan, Plan};
pub use run::{Generated, Outcome};

use crate::models::{Capabilities, LoadedModels};
use crate::request::RequestDefaults;

/// The loaded models and the request defaults: everything a registration needs besides its
/// request.
pub struct Registrar {
    models: LoadedModels,
    defaults: RequestDefaults,
}

impl Registrar {
    pub fn new(models: LoadedModels, defaults: RequestDefaults) -> Registrar {
        Registrar { models, defaults }
    }

    pub fn capabilities(&self) -> &Capabilities {
        &self.models.capabilities
    }

    /// [`LoadedModels::capabilities_now`].
    pub fn capabilities_now(&self) -> Capabilities {
        self.models.capabilities_now()
    }
}
