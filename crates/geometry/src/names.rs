//! The names of the choices users make (estimator, refinement, image source, fusion, ...): one
//! spelling per choice, its serde name, which the command line, the server's JSON, the settings
//! file and every report share. Enums implement `FromStr` and `Display` through [`choice_names!`].

use serde::Serialize;
use serde::de::DeserializeOwned;

/// Parse `text` as the choice whose serde name (or alias) it is; the error lists the choices.
pub fn parse<T: DeserializeOwned>(text: &str, what: &str) -> Result<T, String> {
    serde_json::from_value(serde_json::Value::String(text.to_string())).map_err(|e| {
        // serde says "unknown variant `x`, expected one of `a`, `b`": keep the choices.
        let msg = e.to_string();
        let choices = msg.split_once("expected ").map_or(msg.as_str(), |(_, c)| c).replace('`', "");
        format!("unknown {what} {text:?}: expected {choices}")
    })
}

/// The serde name of a unit variant.
pub fn name<T: Serialize>(value: &T) -> String {
    match serde_json::to_value(value) {
        Ok(serde_json::Value::String(s)) => s,
        _ => String::from("?"),
    }
}

/// `FromStr` and `Display` from the serde names, so clap, serde and reports spell alike.
#[macro_export]
macro_rules! choice_names {
    ($($ty:ty => $what:literal),+ $(,)?) => {$(
        impl std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                $crate::names::parse(s, $what)
            }
        }
        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(&$crate::names::name(self))
            }
        }
    )+};
}

#[cfg(test)]
mod tests {
    use crate::register::params::Method;
    use crate::register::refine::RefineMethod;

    #[test]
    fn names_round_trip_and_errors_list_the_choices() {
        for m in [Method::Auto, Method::Kcore, Method::Ransac, Method::SeedCliques] {
            assert_eq!(m.to_string().parse::<Method>().unwrap(), m);
        }
        assert_eq!("point-to-plane".parse::<RefineMethod>().unwrap(), RefineMethod::PointToPlane);
        assert_eq!(RefineMethod::PointToPlane.to_string(), "point_to_plane");
        let e = "magic".parse::<Method>().unwrap_err();
        assert!(e.contains("\"magic\"") && e.contains("kcore, ransac, seed_cliques, auto"), "{e}");
    }
}
