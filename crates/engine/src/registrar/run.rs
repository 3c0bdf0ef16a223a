//! Running a plan: generated images (in lockstep for a batch of plans), the views the fusion
//! lifts features from, the match sets, the selection and the products.

use super::{Plan, Registrar};
use crate::error::{Error, ErrorCode, Result};
use crate::features::lift::View;
use crate::features::sets::{dense_sets, keypoint_set};
use crate::features::{GeneratedView, GeneratedViews, ImageBackend, ImageSource};
use crate::generate::Progress;
use crate::generation::{PairConditions, conditions};
use crate::job::GenerationReport;
use crate::preview::{encode_png, render_preview};
use crate::register::pipeline::{Observer, Stage, finish, geometric_matches, prepare};
use crate::register::result::{
    FusionChoice, FusionSet, ImageOrigin, ImageSourceUsed, RegistrationResult, from_matrix_rows,
};
use crate::register::stats::SetStats;
use crate::request::ImageName;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

/// One plan's share of a lockstep generation.
pub struct Generated {
    pub views: GeneratedViews,
    /// PNG images: condition, source, target, canvas.
    pub images: Vec<(ImageName, Vec<u8>)>,
    pub seed: u64,
    pub batch_size: usize,
    pub seconds: f64,
}

/// What a run makes.
pub struct Outcome {
    pub result: RegistrationResult,
    /// PNG-encoded images by name: the generated ones when generation ran, and those the plan asks for.
    pub images: BTreeMap<ImageName, Arc<Vec<u8>>>,
    pub generation: GenerationReport,
    /// The generated views, for callers that colour points from them.
    pub generated: Option<GeneratedViews>,
}

/// The views of one registration and what the report says of them.
struct Views {
    pair: Option<(View, View)>,
    used: ImageSourceUsed,
    origins: (Option<ImageOrigin>, Option<ImageOrigin>),
    why: String,
}

impl Views {
    fn none(why: impl Into<String>, origins: (Option<ImageOrigin>, Option<ImageOrigin>)) -> Views {
        Views { pair: None, used: ImageSourceUsed::None, origins, why: why.into() }
    }
}

fn generated_views(g: &GeneratedViews, why: &str) -> Views {
    let view = |v: &GeneratedView| View::generated(v.image.clone(), v.depth.clone(), v.camera, v.pose);
    Views {
        pair: Some((view(&g.source), view(&g.target))),
        used: ImageSourceUsed::Generated,
        origins: (Some(ImageOrigin::Generated), Some(ImageOrigin::Generated)),
        why: format!(
            "images: {why} (source camera: {}; target camera: {})",
            g.source.camera_description, g.target.camera_description
        ),
    }
}

impl Registrar {
    /// The image pairs of `plans` (all of one batch key) generated together: one ControlNet +
    /// UNet call per denoising step for all of them, each pair with its own seeded noise. A plan
    /// whose clouds cannot be rendered fails alone; `progress` can stop the whole run.
    pub fn generate(&self, plans: &[&Plan], progress: &dyn Progress) -> Vec<Result<Generated>> {
        let Some(generator) = self.models.features.sd.clone() else {
            let why = self.capabilities().generation_reason.clone().unwrap_or_default();
            return plans.iter().map(|_| Err(Error::new(ErrorCode::ModelUnavailable, why.clone()))).collect();
        };
        let Some(first) = plans.first() else { return Vec::new() };
        let params = &first.generation.params;
        let rendered: Vec<Result<PairConditions>> =
            plans.iter().map(|p| conditions(&p.source.cloud, &p.target.cloud, params)).collect();
        let requests: Vec<_> = rendered
            .iter()
            .zip(plans)
            .filter_map(|(c, p)| c.as_ref().ok().map(|c| c.request(p.params.seed)))
            .collect();
        let t0 = Instant::now();
        let pairs = if requests.is_empty() {
            Ok(Vec::new())
        } else {
            generator.generate(params, &requests, progress)
        };
        let seconds = t0.elapsed().as_secs_f64();
        // Hand each rendered plan its pair, in order; a failed render keeps its own error.
        let mut pairs = pairs.map(Vec::into_iter);
        rendered
            .iter()
            .zip(plans)
            .map(|(c, plan)| {
                let c = c.as_ref().map_err(Clone::clone)?;
                let pair = match &mut pairs {
                    Ok(it) => it.next().ok_or_else(|| Error::internal("a generated pair went missing"))?,
                    Err(e) => return Err(e.clone()),
                };
                let images = vec![
                    (ImageName::Condition, encode_png(&pair.condition)),
                    (ImageName::Source, encode_png(&pair.source)),
                    (ImageName::Target, encode_png(&pair.target)),
                    (ImageName::Canvas, encode_png(&pair.canvas)),
                ];
                let views = c.views(&pair);
                Ok(Generated { views, images, seed: plan.params.seed, batch_size: requests.len(), seconds })
            })
            .collect()
    }

    /// Register the plan's pair: `generated` is its share of a generation when the plan asked
    /// for one. The result's `fusion` says which images were used and which set won, and why.
    pub fn run(&self, plan: &Plan, generated: Option<Generated>, obs: &dyn Observer) -> Result<Outcome> {
        let caps = self.capabilities();
        if plan.generation.run && generated.is_none() {
            return Err(Error::internal("the plan generates but no generated images were given"));
        }
        let mut generation = GenerationReport {
            requested: plan.generation.run,
            ran: generated.is_some(),
            reason: if generated.is_none() && (plan.generation.run || !caps.generation) {
                caps.generation_reason.clone()
            } else {
                None
            },
            seed: None,
            batch_size: None,
            seconds: None,
        };
        let mut images = BTreeMap::new();
        let mut views_generated = None;
        if let Some(g) = generated {
            generation.seed = Some(g.seed);
            generation.batch_size = Some(g.batch_size);
            generation.seconds = Some(g.seconds);
            for (name, png) in g.images {
                images.insert(name, Arc::new(png));
            }
            views_generated = Some(g.views);
        }
        let (source, target) = (&plan.source.cloud, &plan.target.cloud);
        let (p, o) = (&plan.params, &plan.fusion);
        let mut pair = prepare(source, target, p, obs)?;
        let geometry = geometric_matches(&mut pair, p);
        let t0 = Instant::now();
        let views = self.views(plan, views_generated.as_ref())?;
        let mut sets_report = vec![FusionSet {
            label: geometry.label,
            matches: geometry.matches.len(),
            stats: SetStats::Geometry,
        }];
        let mut backends = Vec::new();
        let mut sets = vec![geometry];
        if let Some((vs, vt)) = &views.pair {
            for &b in &o.image_features {
                backends.push(b);
                let made = match b {
                    ImageBackend::Keypoints => vec![keypoint_set(&pair, vs, vt, o, p.seed)],
                    _ => dense_sets(&pair, vs, vt, b, o, p, &self.models.features)?,
                };
                for (set, stats) in made {
                    sets_report.push(FusionSet { label: set.label, matches: set.matches.len(), stats });
                    sets.push(set);
                }
            }
        }
        let seconds = t0.elapsed().as_secs_f64();
        let (mut result, fallback) = finish(source, target, pair, sets, p, obs, o.fallback)?;
        let (applied, winner_why) = match fallback {
            Some(f) => (f.applied, f.why),
            None => (false, "geometry only: no image-feature set ran".to_string()),
        };
        result.fusion = Some(FusionChoice {
            image_source: views.used,
            source_view: views.origins.0,
            target_view: views.origins.1,
            backends,
            strategy: if views.pair.is_some() { o.strategies() } else { Vec::new() },
            sets: sets_report,
            winner: result.match_set,
            fallback_applied: applied,
            why: format!("{}; {winner_why}", views.why),
            seconds,
        });
        if plan.images.contains(&ImageName::Preview) {
            obs.stage(Stage::Rendering);
            let t = from_matrix_rows(&result.transform);
            images.insert(ImageName::Preview, Arc::new(render_preview(source, target, &t)));
        }
        Ok(Outcome { result, images, generation, generated: views_generated })
    }

    /// The views' images per the plan's image source: uploaded colour when both views have
    /// it, else the generated pair (auto, or asked for), else none, with the reason.
    fn views(&self, plan: &Plan, generated: Option<&GeneratedViews>) -> Result<Views> {
        let o = &plan.fusion;
        if o.image_source == ImageSource::None || o.image_features.is_empty() {
            return Ok(Views::none("images: none (asked for no image features)", (None, None)));
        }
        if o.image_source == ImageSource::Generated {
            let g = generated
                .ok_or_else(|| Error::internal("image source \"generated\" without generated images"))?;
            return Ok(generated_views(g, "generated"));
        }
        let (source, target) = (&plan.source.cloud, &plan.target.cloud);
        let (vs, vt) = rayon::join(
            || View::new(source, plan.source_image.as_ref()),
            || View::new(target, plan.target_image.as_ref()),
        );
        let origins = (vs.as_ref().map(|v| v.origin), vt.as_ref().map(|v| v.origin));
        match (vs, vt) {
            (Some(vs), Some(vt)) => Ok(Views {
                pair: Some((vs, vt)),
                used: ImageSourceUsed::Color,
                origins,
                why: "images: colour seen through each cloud's camera".into(),
            }),
            // The plan checked that both views have colour; a view can still fail to render.
            _ if o.image_source == ImageSource::Color => Err(Error::new(
                ErrorCode::InvalidPointCloud,
                "image source \"color\": a cloud's colours could not be rendered through its camera",
            )),
            _ => match generated {
                Some(g) => Ok(generated_views(g, "generated (auto: no colour for both views)")),
                None => Ok(Views::none(
                    "images: none (auto: no colour for both views, no generated images)",
                    origins,
                )),
            },
        }
    }
}
