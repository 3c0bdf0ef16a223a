//! The weight flags of the trained image features, one per row of the table of backends
//! (`gpcr::features::backends`): `--dinov2 DIR`, `--alike DIR [--alike-size t|s|n|l]`,
//! `--xfeat FILE`. Made from the table, so a new backend gets its flag with its row.

use clap::builder::PossibleValuesParser;
use clap::{Arg, ArgMatches, Args, Command, FromArgMatches};
use gpcr::engine::choices::ImageBackend;
use gpcr::features::backends::{PathForm, WeightsPath, WeightsSpec, with_weights};
use std::path::PathBuf;

/// The backends' weights the flags name.
#[derive(Debug, Clone, Default)]
pub struct WeightFlags {
    pub weights: Vec<(ImageBackend, WeightsPath)>,
}

fn value_name(w: &WeightsSpec) -> &'static str {
    match w.path {
        PathForm::Folder => "DIR",
        PathForm::File => "FILE",
        PathForm::FileOrFolder => "PATH",
    }
}

/// A setting's long flag: `alike_size` is `--alike-size`.
fn long(key: &str) -> String {
    key.replace('_', "-")
}

/// How the flags load a backend's weights: `--alike PATH [--alike-size t|s|n|l]`.
fn usage(b: ImageBackend, w: &WeightsSpec) -> String {
    let variant = w.variant.as_ref().map(|v| format!(" [--{} {}]", long(v.key), v.choices.join("|")));
    format!("--{} {}{}", long(&b.to_string()), value_name(w), variant.unwrap_or_default())
}

/// How a command-line user turns on a backend whose weights are missing.
pub fn weights_flag_hint(b: ImageBackend, w: &WeightsSpec) -> String {
    format!("pass {}, {}; `gpcr models sources` says where to get them", usage(b, w), w.form)
}

/// Where each backend's weights come from and the flag and setting that load them, for
/// `gpcr models sources`.
pub fn sources() -> String {
    let mut out = String::new();
    for (s, w) in with_weights() {
        let name = s.backend.to_string();
        let variant = w.variant.as_ref().map(|v| format!(", models.{} = {:?}", v.key, v.default));
        out += &wrapped(&format!("{name:<8}"), w.provenance);
        out += &format!(
            "        Load: {}  |  models.{name} = {}{}\n",
            usage(s.backend, w),
            value_name(w),
            variant.unwrap_or_default()
        );
    }
    out
}

/// `text` after `first`, wrapped at 96 columns under an 8-column indent.
fn wrapped(first: &str, text: &str) -> String {
    let (mut out, mut line) = (String::new(), first.to_string());
    for word in text.split_whitespace() {
        if line.len() + word.len() >= 96 && !line.trim().is_empty() {
            out += line.trim_end();
            out.push('\n');
            line = " ".repeat(8);
        }
        line += word;
        line.push(' ');
    }
    out += line.trim_end();
    out.push('\n');
    out
}

impl Args for WeightFlags {
    fn augment_args(mut cmd: Command) -> Command {
        for (s, w) in with_weights() {
            let name = s.backend.to_string();
            cmd = cmd.arg(
                Arg::new(name.clone())
                    .long(long(&name))
                    .value_name(value_name(w))
                    .value_parser(clap::value_parser!(PathBuf))
                    .help(format!(
                        "{} weights, {}, for --image-features {name} (see `gpcr models sources`)",
                        w.title, w.form
                    )),
            );
            if let Some(v) = &w.variant {
                cmd = cmd.arg(
                    Arg::new(v.key)
                        .long(long(v.key))
                        .value_name(v.key.to_uppercase())
                        .value_parser(PossibleValuesParser::new(v.choices))
                        .default_value(v.default)
                        .help(format!("{} (--{name})", v.what)),
                );
            }
        }
        cmd
    }

    fn augment_args_for_update(cmd: Command) -> Command {
        Self::augment_args(cmd)
    }
}

impl FromArgMatches for WeightFlags {
    fn from_arg_matches(m: &ArgMatches) -> Result<Self, clap::Error> {
        let mut flags = WeightFlags::default();
        flags.update_from_arg_matches(m)?;
        Ok(flags)
    }

    fn update_from_arg_matches(&mut self, m: &ArgMatches) -> Result<(), clap::Error> {
        for (s, w) in with_weights() {
            let Some(path) = m.get_one::<PathBuf>(&s.backend.to_string()) else { continue };
            let variant = w.variant.as_ref().and_then(|v| m.get_one::<String>(v.key)).cloned();
            self.weights.retain(|(b, _)| *b != s.backend);
            self.weights.push((s.backend, WeightsPath { path: path.clone(), variant }));
        }
        Ok(())
    }
}
