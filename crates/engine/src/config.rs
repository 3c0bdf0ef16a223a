//! Server settings: defaults (the embedded `config/default.toml`) < config file < `GPCR_*`
//! environment < command-line flags, validated once at start with messages that say what to
//! change.

use crate::error::{Error, ErrorCode, Result};
use crate::features::ImageBackend;
use crate::features::backends::{PathForm, VariantSpec, WeightsPath, WeightsSpec, with_weights};
use crate::generate::{GenerationParams, Precision};
use crate::register::params::Method;
use crate::register::refine::RefineMethod;
use figment::Figment;
use figment::providers::{Format, Serialized, Toml};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::Path;

/// The defaults, embedded so `gpcr serve` works from any directory with no file.
pub const DEFAULT_TOML: &str = include_str!("../../../config/default.toml");

// No `#[serde(default)]` anywhere: the embedded file must name every field (a test checks it
// parses), and `deny_unknown_fields` turns typos in user files into start-up errors.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Settings {
    pub server: ServerSettings,
    pub limits: LimitSettings,
    pub queue: QueueSettings,
    pub results: ResultSettings,
    pub registration: RegistrationDefaults,
    pub models: ModelSettings,
    /// The generator's settings for requests that leave them out: the generator's own type.
    pub generation: GenerationParams,
    pub store: StoreSettings,
}

/// Where jobs live: this process's memory, or a Redis shared by every replica.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum StoreBackend {
    Memory,
    Redis,
}

/// What a replica does: accept and answer (`api`), run jobs (`worker`), or both (`all`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    All,
    Api,
    Worker,
}

gpcr_geometry::choice_names!(StoreBackend => "store backend", Role => "role");

impl Role {
    pub fn runs_jobs(self) -> bool {
        self != Role::Api
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StoreSettings {
    pub backend: StoreBackend,
    pub url: String,
    pub key_prefix: String,
    pub visibility_timeout_s: u64,
    pub max_attempts: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ServerSettings {
    pub bind: String,
    pub body_limit_mib: u64,
    pub upload_timeout_s: u64,
    pub max_concurrent_parses: usize,
    pub max_wait_s: u64,
    pub cors_origins: Vec<String>,
    pub auth_token: String,
    pub log_format: LogFormat,
    pub shutdown_grace_s: u64,
    pub role: Role,
    pub replica: String,
    /// Serve the browser page at `/` and its assets under `/ui/`.
    pub ui: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LimitSettings {
    pub max_points: usize,
    pub max_batch_pairs: usize,
    /// Memory the uploads being parsed at once may take, MiB (from their headers).
    pub parse_memory_mib: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct QueueSettings {
    pub capacity: usize,
    pub batch_max_pairs: usize,
    pub batch_window_ms: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ResultSettings {
    pub ttl_s: u64,
    pub memory_budget_mib: u64,
}

/// What the options a request leaves out become (`[registration]`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct RegistrationDefaults {
    pub voxel: f32,
    pub method: Method,
    pub refine: RefineMethod,
    pub seed: u64,
    pub correspondences: usize,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Text,
    Json,
}

// No `deny_unknown_fields` here: the flattened `weights` takes every other key, and `validate`
// refuses those that are not in the table of backends.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelSettings {
    pub sd: String,
    pub controlnet: String,
    /// LoRA adapters of the UNet (a folder with pytorch_lora_weights.safetensors or the
    /// file); empty = none.
    #[serde(default)]
    pub unet_lora: String,
    pub dtype: Precision,
    /// Where the models run: auto, cpu, cuda or cuda:N.
    #[serde(default)]
    pub device: crate::device::DeviceChoice,
    /// The trained image-feature backends' weights, keyed as the table of backends says
    /// (`features::backends`): `models.<backend>` is a path (empty = off), and a backend with a
    /// variant has `models.<variant>` beside it (`alike_size`).
    #[serde(flatten)]
    pub weights: BTreeMap<String, String>,
}

impl ModelSettings {
    /// The configured weights, for the model loader.
    pub fn backend_weights(&self) -> Vec<(ImageBackend, WeightsPath)> {
        let set = |k: &str| self.weights.get(k).filter(|v| !v.is_empty()).cloned();
        with_weights()
            .filter_map(|(s, w)| {
                let path = set(&s.backend.to_string())?;
                let variant = w.variant.as_ref().and_then(|v| set(v.key));
                Some((s.backend, WeightsPath { path: path.into(), variant }))
            })
            .collect()
    }

    /// Each weights key is a backend with weights or its variant, each value of the right kind.
    fn validate_weights(&self) -> Result<()> {
        let keys = weights_keys();
        for (key, value) in &self.weights {
            let Some((_, w, variant)) = keys.iter().find(|(k, ..)| k == key) else {
                let known: Vec<&str> = keys.iter().map(|(k, ..)| k.as_str()).collect();
                return Err(config_error(format!(
                    "models.{key} is not a setting: [models] has sd, controlnet, unet_lora, dtype, device and the image features' {}",
                    known.join(", ")
                )));
            };
            if let Some(v) = variant {
                if !v.choices.contains(&value.as_str()) {
                    return Err(config_error(format!(
                        "models.{key} = {value:?}: the {} is one of {}",
                        v.what,
                        v.choices.join(", ")
                    )));
                }
                continue;
            }
            let path = Path::new(value);
            let (exists, what) = match w.path {
                PathForm::Folder => (path.is_dir(), "folder"),
                PathForm::File => (path.is_file(), "file"),
                PathForm::FileOrFolder => (path.exists(), "file or folder"),
            };
            if !value.is_empty() && !exists {
                return Err(config_error(format!(
                    "models.{key} = {value:?}: no such {what}: point it at {} (see `gpcr models sources`), or leave it empty",
                    w.form
                )));
            }
        }
        Ok(())
    }
}

/// The `[models]` keys the table of backends adds: each backend's path, and its variant's key
/// beside it (with the variant).
fn weights_keys() -> Vec<(String, &'static WeightsSpec, Option<&'static VariantSpec>)> {
    with_weights()
        .flat_map(|(s, w)| {
            let variant = w.variant.as_ref().map(|v| (v.key.to_string(), w, Some(v)));
            std::iter::once((s.backend.to_string(), w, None)).chain(variant)
        })
        .collect()
}

/// How a server operator turns on a backend whose weights are missing.
pub fn weights_setting_hint(b: ImageBackend, w: &WeightsSpec) -> String {
    let key = format!("models.{b}");
    let variant =
        w.variant.as_ref().map(|v| format!(" and models.{} to one of {}", v.key, v.choices.join(", ")));
    let env = env_name(&key);
    format!(
        "set {key} ({env}) to {}{}; `gpcr models sources` says where to get them",
        w.form,
        variant.unwrap_or_default()
    )
}

/// Command-line flags that override everything else (None = not given).
#[derive(Debug, Clone, Default, Serialize)]
pub struct FlagOverrides {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bind: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub role: Option<Role>,
}

fn config_error(message: String) -> Error {
    Error::new(ErrorCode::InvalidArgument, message)
}

impl Settings {
    /// Load with full precedence. `file` is `--config`; `env` is the process environment
    /// (passed in so tests can use their own).
    pub fn load(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
        flags: &FlagOverrides,
    ) -> Result<Settings> {
        let mut fig = Figment::from(Toml::string(DEFAULT_TOML));
        if let Some(path) = file {
            let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, &e))?;
            fig = fig.merge(Toml::string(&text));
        }
        // The environment comes in as pairs (not figment's Env provider, which reads the process
        // environment) so tests and embedders can pass their own.
        let pairs: Vec<(String, String)> =
            env.into_iter().filter(|(k, _)| k.starts_with("GPCR_") && k.contains("__")).collect();
        let mut env_doc = serde_json::Map::new();
        for (k, v) in &pairs {
            let path: Vec<String> = k["GPCR_".len()..].split("__").map(|s| s.to_ascii_lowercase()).collect();
            insert_path(&mut env_doc, &path, env_value(v));
        }
        fig = fig.merge(Serialized::defaults(serde_json::Value::Object(env_doc)));
        if let Some(b) = &flags.bind {
            fig = fig.merge(Serialized::default("server.bind", b));
        }
        if let Some(r) = flags.role {
            fig = fig.merge(Serialized::default("server.role", r));
        }
        let s: Settings = fig.extract().map_err(|e| {
            let where_ = file.map(|p| format!(" (config file {})", p.display())).unwrap_or_default();
            config_error(format!("invalid configuration{where_}: {e}"))
        })?;
        s.validate()?;
        Ok(s)
    }

    /// The settings as `--print-config` shows them: the bearer token masked.
    pub fn printable(&self) -> Settings {
        let mut s = self.clone();
        if !s.server.auth_token.is_empty() {
            s.server.auth_token = "***".into();
        }
        // A password in the store URL is as secret as the token.
        s.store.url = mask_password(&s.store.url);
        s
    }

    /// This replica's name in metrics and in its workers' claims: `server.replica`, else the
    /// host name and the port.
    pub fn replica_name(&self) -> String {
        if !self.server.replica.is_empty() {
            return self.server.replica.clone();
        }
        let host = std::fs::read_to_string("/etc/hostname")
            .ok()
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty())
            .or_else(|| std::env::var("HOSTNAME").ok())
            .unwrap_or_else(|| "gpcr".into());
        let port = self.server.bind.rsplit(':').next().unwrap_or("0");
        format!("{host}:{port}")
    }

    /// The embedded defaults.
    pub fn defaults() -> Settings {
        Settings::load(None, Vec::new(), &FlagOverrides::default()).expect("embedded defaults are valid")
    }

    pub fn bind_addr(&self) -> Result<SocketAddr> {
        self.server.bind.parse().map_err(|_| {
            config_error(format!(
                "server.bind = {:?} is not an address:port such as 127.0.0.1:8080 (set --bind, GPCR_SERVER__BIND or server.bind)",
                self.server.bind
            ))
        })
    }

    /// Check every setting whose value could only fail later; say which knob to turn.
    pub fn validate(&self) -> Result<()> {
        self.bind_addr()?;
        let positive = [
            ("server.body_limit_mib", self.server.body_limit_mib as f64),
            ("server.upload_timeout_s", self.server.upload_timeout_s as f64),
            ("server.max_concurrent_parses", self.server.max_concurrent_parses as f64),
            ("limits.max_points", self.limits.max_points as f64),
            ("limits.max_batch_pairs", self.limits.max_batch_pairs as f64),
            ("limits.parse_memory_mib", self.limits.parse_memory_mib as f64),
            ("queue.capacity", self.queue.capacity as f64),
            ("queue.batch_max_pairs", self.queue.batch_max_pairs as f64),
            ("results.ttl_s", self.results.ttl_s as f64),
            ("results.memory_budget_mib", self.results.memory_budget_mib as f64),
            ("generation.steps", self.generation.steps as f64),
            ("generation.width", self.generation.width as f64),
            ("generation.height", self.generation.height as f64),
            ("store.visibility_timeout_s", self.store.visibility_timeout_s as f64),
            ("store.max_attempts", self.store.max_attempts as f64),
        ];
        for (name, v) in positive {
            if v <= 0.0 {
                return Err(config_error(format!(
                    "{name} = {v}: must be at least 1 (set it in the config file or as {})",
                    env_name(name)
                )));
            }
        }
        // The generation defaults must meet the generator's own ranges, or every request that
        // leaves them as they are would be refused.
        if let Err(e) = self.generation.validate(8) {
            let field = e.details.get("field").and_then(|v| v.as_str()).unwrap_or("settings");
            let name = format!("generation.{field}");
            return Err(config_error(format!(
                "{name}: {} (set it in the config file or as {})",
                e.message,
                env_name(&name)
            )));
        }
        if self.store.backend == StoreBackend::Memory && self.server.role != Role::All {
            return Err(config_error(format!(
                "server.role = \"{}\" needs a shared job store: set store.backend = \"redis\" and store.url (GPCR_STORE__BACKEND, GPCR_STORE__URL), or use role \"all\"",
                self.server.role
            )));
        }
        if self.store.backend == StoreBackend::Redis
            && !(self.store.url.starts_with("redis://")
                || self.store.url.starts_with("rediss://")
                || self.store.url.starts_with("unix://"))
        {
            return Err(config_error(format!(
                "store.url = {:?}: use redis://host:6379/0 (rediss:// for TLS; a password as redis://:secret@host)",
                self.printable().store.url
            )));
        }
        if self.store.key_prefix.is_empty() || self.store.key_prefix.contains(char::is_whitespace) {
            return Err(config_error(format!(
                "store.key_prefix = {:?}: use a non-empty name without spaces, e.g. \"gpcr\"",
                self.store.key_prefix
            )));
        }
        if !(self.registration.voxel.is_finite() && self.registration.voxel >= 0.0) {
            return Err(config_error(format!(
                "registration.voxel = {}: use 0 (automatic) or a positive size",
                self.registration.voxel
            )));
        }
        if !self.generation.width.is_multiple_of(8) || !self.generation.height.is_multiple_of(8) {
            return Err(config_error(format!(
                "generation.width/height = {}x{}: must be multiples of 8 (the VAE downsamples by 8)",
                self.generation.width, self.generation.height
            )));
        }
        if self.models.sd.is_empty() != self.models.controlnet.is_empty() {
            let (set, unset) =
                if self.models.sd.is_empty() { ("controlnet", "sd") } else { ("sd", "controlnet") };
            return Err(config_error(format!(
                "models.{set} is set but models.{unset} is empty: generation needs both (or neither)"
            )));
        }
        for (name, dir) in [("models.sd", &self.models.sd), ("models.controlnet", &self.models.controlnet)] {
            if !dir.is_empty() && !Path::new(dir).is_dir() {
                return Err(config_error(format!(
                    "{name} = {dir:?}: no such folder (point it at a diffusers-layout model folder, or leave it empty to serve without generation)"
                )));
            }
        }
        self.models.validate_weights()?;
        if !self.models.unet_lora.is_empty() && self.models.sd.is_empty() {
            return Err(config_error(format!(
                "models.unet_lora = {:?} adapts the Stable Diffusion UNet, but models.sd is empty",
                self.models.unet_lora
            )));
        }
        let lora = &self.models.unet_lora;
        if !lora.is_empty() && !Path::new(lora).exists() {
            return Err(config_error(format!(
                "models.unet_lora = {lora:?}: no such file or folder (a folder with pytorch_lora_weights.safetensors, or that file), or leave it empty"
            )));
        }
        Ok(())
    }
}

fn env_name(dotted: &str) -> String {
    format!("GPCR_{}", dotted.replace('.', "__").to_ascii_uppercase())
}

/// Environment values are strings; read numbers, booleans and TOML arrays as such.
fn env_value(v: &str) -> serde_json::Value {
    if let Ok(x) = v.parse::<i64>() {
        return x.into();
    }
    if let Ok(x) = v.parse::<f64>() {
        return x.into();
    }
    if v == "true" || v == "false" {
        return (v == "true").into();
    }
    if v.starts_with('[')
        && let Ok(t) = toml::from_str::<toml::Value>(&format!("x = {v}"))
        && let Ok(j) = serde_json::to_value(&t["x"])
    {
        return j;
    }
    v.into()
}

fn insert_path(
    doc: &mut serde_json::Map<String, serde_json::Value>,
    path: &[String],
    value: serde_json::Value,
) {
    match path {
        [] => {}
        [last] => {
            doc.insert(last.clone(), value);
        }
        [head, rest @ ..] => {
            let entry =
                doc.entry(head.clone()).or_insert_with(|| serde_json::Value::Object(Default::default()));
            if let serde_json::Value::Object(m) = entry {
                insert_path(m, rest, value);
            }
        }
    }
}

/// A URL with its password masked, the user kept: `redis://user:secret@host` shown as
/// `redis://user:***@host` (a user alone, `redis://secret@host`, is masked whole). The one
/// masker for messages and printed settings.
pub fn mask_password(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => {
            let cred = &url[s + 3..at];
            match cred.find(':') {
                Some(c) => format!("{}{}:***{}", &url[..s + 3], &cred[..c], &url[at..]),
                None => format!("{}***{}", &url[..s + 3], &url[at..]),
            }
        }
        _ => url.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    #[test]
    fn embedded_defaults_parse_and_validate() {
        let s = Settings::defaults();
        assert_eq!(s.server.bind, "127.0.0.1:8080");
        assert_eq!(s.queue.capacity, 64);
        assert!(s.models.sd.is_empty());
    }

    #[test]
    fn the_weights_settings_are_the_table_of_backends() {
        // The embedded file documents every key of the table, empty: every backend off.
        let s = Settings::defaults();
        for (b, w) in with_weights() {
            assert!(
                s.models.weights.contains_key(&b.backend.to_string()),
                "default.toml lacks models.{}",
                b.backend
            );
            if let Some(v) = &w.variant {
                assert_eq!(s.models.weights.get(v.key).map(String::as_str), Some(v.default));
            }
        }
        assert!(s.models.backend_weights().is_empty());
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("xfeat.onnx");
        std::fs::write(&file, b"").unwrap();
        let at = |pairs: &[(&str, &str)]| Settings::load(None, env(pairs), &FlagOverrides::default());
        let path = file.display().to_string();
        let s = at(&[("GPCR_MODELS__XFEAT", &path), ("GPCR_MODELS__ALIKE_SIZE", "l")]).unwrap();
        assert_eq!(s.models.backend_weights(), vec![(ImageBackend::Xfeat, WeightsPath::new(&file))]);
        let folder = dir.path().display().to_string();
        let s = at(&[("GPCR_MODELS__ALIKE", &folder), ("GPCR_MODELS__ALIKE_SIZE", "n")]).unwrap();
        let alike = WeightsPath { path: dir.path().into(), variant: Some("n".into()) };
        assert_eq!(s.models.backend_weights(), vec![(ImageBackend::Alike, alike)]);
        // Each wrong value names its key and what it should be.
        let e = at(&[("GPCR_MODELS__XFEAT", &folder)]).unwrap_err();
        assert!(e.message.contains("models.xfeat") && e.message.contains("no such file"), "{}", e.message);
        let e = at(&[("GPCR_MODELS__DINOV2", &path)]).unwrap_err();
        assert!(e.message.contains("models.dinov2") && e.message.contains("no such folder"), "{}", e.message);
        let e = at(&[("GPCR_MODELS__ALIKE_SIZE", "xl")]).unwrap_err();
        assert!(
            e.message.contains("models.alike_size = \"xl\"") && e.message.contains("t, s, n, l"),
            "{}",
            e.message
        );
        let e = at(&[("GPCR_MODELS__XFEET", &path)]).unwrap_err();
        assert!(
            e.message.contains("models.xfeet is not a setting") && e.message.contains("xfeat"),
            "{}",
            e.message
        );
    }

    #[test]
    fn precedence_file_env_flags() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("c.toml");
        std::fs::write(
            &f,
            "[queue]\ncapacity = 5\nbatch_window_ms = 7\n[server]\nbind = \"127.0.0.1:9000\"\n",
        )
        .unwrap();
        let flags = FlagOverrides { bind: Some("127.0.0.1:9100".into()), ..Default::default() };
        let s = Settings::load(
            Some(&f),
            env(&[("GPCR_QUEUE__CAPACITY", "9"), ("GPCR_SERVER__CORS_ORIGINS", "[\"*\"]")]),
            &flags,
        )
        .unwrap();
        assert_eq!(s.queue.capacity, 9, "env beats file");
        assert_eq!(s.queue.batch_window_ms, 7, "file beats defaults");
        assert_eq!(s.server.bind, "127.0.0.1:9100", "flags beat everything");
        assert_eq!(s.server.cors_origins, vec!["*".to_string()]);
    }

    #[test]
    fn bad_settings_say_what_to_change() {
        let e = Settings::load(None, env(&[("GPCR_QUEUE__CAPACITY", "0")]), &FlagOverrides::default())
            .unwrap_err();
        assert!(
            e.message.contains("queue.capacity") && e.message.contains("GPCR_QUEUE__CAPACITY"),
            "{}",
            e.message
        );
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("c.toml");
        std::fs::write(&f, "[queue]\ncapacty = 5\n").unwrap();
        let e = Settings::load(Some(&f), Vec::new(), &FlagOverrides::default()).unwrap_err();
        assert!(e.message.contains("capacty"), "{}", e.message);
        let e = Settings::load(
            None,
            Vec::new(),
            &FlagOverrides { bind: Some("nowhere".into()), ..Default::default() },
        )
        .unwrap_err();
        assert!(e.message.contains("server.bind"), "{}", e.message);
        let e = Settings::load(None, env(&[("GPCR_MODELS__SD", "/no/such/dir")]), &FlagOverrides::default())
            .unwrap_err();
        assert!(e.message.contains("models.sd"), "{}", e.message);
        let e = Settings::load(None, env(&[("GPCR_MODELS__UNET_LORA", "/tmp")]), &FlagOverrides::default())
            .unwrap_err();
        assert!(e.message.contains("models.unet_lora") && e.message.contains("models.sd"), "{}", e.message);
        let e =
            Settings::load(None, env(&[("GPCR_REGISTRATION__REFINE", "gicpp")]), &FlagOverrides::default())
                .unwrap_err();
        assert!(e.message.contains("refine") && e.message.contains("point_to_plane"), "{}", e.message);
        let e = Settings::load(None, env(&[("GPCR_GENERATION__WIDTH", "500")]), &FlagOverrides::default())
            .unwrap_err();
        assert!(
            e.message.contains("generation.width") && e.message.contains("GPCR_GENERATION__WIDTH"),
            "{}",
            e.message
        );
        let e = Settings::load(None, env(&[("GPCR_SERVER__ROLE", "api")]), &FlagOverrides::default())
            .unwrap_err();
        assert!(e.message.contains("store.backend"), "{}", e.message);
        let e = Settings::load(
            None,
            env(&[("GPCR_STORE__BACKEND", "redis"), ("GPCR_STORE__URL", "http://:pw@x")]),
            &FlagOverrides::default(),
        )
        .unwrap_err();
        assert!(e.message.contains("store.url") && !e.message.contains("pw"), "{}", e.message);
    }

    #[test]
    fn printed_settings_mask_the_token() {
        let s =
            Settings::load(None, env(&[("GPCR_SERVER__AUTH_TOKEN", "s3cret")]), &FlagOverrides::default())
                .unwrap();
        assert_eq!(s.server.auth_token, "s3cret");
        let shown = toml::to_string(&s.printable()).unwrap();
        assert!(!shown.contains("s3cret") && shown.contains("***"), "{shown}");
        let s = Settings::load(
            None,
            env(&[("GPCR_STORE__URL", "redis://:hunter2@db:6379/0")]),
            &FlagOverrides::default(),
        )
        .unwrap();
        let shown = toml::to_string(&s.printable()).unwrap();
        assert!(!shown.contains("hunter2") && shown.contains("redis://:***@db:6379/0"), "{shown}");
    }

    #[test]
    fn passwords_never_appear_in_messages() {
        assert_eq!(mask_password("redis://:hunter2@db:6379/0"), "redis://:***@db:6379/0");
        assert_eq!(mask_password("rediss://app:hunter2@db/1"), "rediss://app:***@db/1");
        assert_eq!(mask_password("redis://hunter2@db/1"), "redis://***@db/1");
        assert_eq!(mask_password("redis://127.0.0.1:6379"), "redis://127.0.0.1:6379");
    }
}
