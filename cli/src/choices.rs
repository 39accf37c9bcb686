//! Options whose values are a library type's names (`--backbone`, `--sampler`, `--ptp`, …), and
//! the `HxW` sizes of `--crop` / `--resize`.
//!
//! The types live in the libraries, which do not depend on clap, so they cannot derive
//! `ValueEnum`; each has a `FromStr` and a `NAMES` list instead. [`choices`] turns the pair into a
//! clap value parser that lists the names in `--help` (`[possible values: …]`) and in the shell
//! completions, while parsing stays the library's own (its aliases, `--ptp K`'s numbers and its
//! error messages keep working).

use std::ffi::OsStr;
use std::marker::PhantomData;
use std::str::FromStr;

use clap::builder::{PossibleValue, TypedValueParser};
use clap::error::ErrorKind;

/// A value parser for `T` that advertises `names`.
pub fn choices<T>(names: &'static [&'static str]) -> Choices<T> {
    Choices {
        names,
        _t: PhantomData,
    }
}

/// See [`choices`].
pub struct Choices<T> {
    names: &'static [&'static str],
    _t: PhantomData<fn() -> T>,
}

impl<T> Clone for Choices<T> {
    fn clone(&self) -> Self {
        choices(self.names)
    }
}

impl<T> TypedValueParser for Choices<T>
where
    T: FromStr<Err = String> + Clone + Send + Sync + 'static,
{
    type Value = T;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &OsStr,
    ) -> Result<T, clap::Error> {
        let name = arg.map(|a| a.to_string()).unwrap_or_else(|| "...".into());
        let s = value.to_str().ok_or_else(|| {
            clap::Error::raw(
                ErrorKind::InvalidUtf8,
                format!("the value of '{name}' is not UTF-8\n"),
            )
            .with_cmd(cmd)
        })?;
        s.parse().map_err(|e: String| {
            clap::Error::raw(
                ErrorKind::InvalidValue,
                format!("invalid value '{s}' for '{name}': {e}\n"),
            )
            .with_cmd(cmd)
        })
    }

    fn possible_values(&self) -> Option<Box<dyn Iterator<Item = PossibleValue> + '_>> {
        Some(Box::new(self.names.iter().copied().map(PossibleValue::new)))
    }
}

/// `--crop` / `--resize`'s `HxW` (`x` or `X`).
pub fn parse_hw(s: &str) -> Result<[usize; 2], String> {
    let (h, w) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s:?} is not HxW"))?;
    let p = |v: &str| v.trim().parse::<usize>().map_err(|e| format!("{s:?}: {e}"));
    Ok([p(h)?, p(w)?])
}

#[cfg(test)]
mod tests {
    use std::str::FromStr;

    fn all_parse<T: FromStr<Err = String>>(names: &[&str]) {
        for n in names {
            assert!(n.parse::<T>().is_ok(), "{n} does not parse");
        }
    }

    /// Every advertised name is one the library accepts.
    #[test]
    fn every_listed_name_parses() {
        use ptpdata_trainer::{diffusion::SamplerKind, models::Backbone, policy::ActionNorm};
        all_parse::<Backbone>(Backbone::NAMES);
        all_parse::<SamplerKind>(SamplerKind::NAMES);
        all_parse::<ActionNorm>(ActionNorm::NAMES);
        all_parse::<ptpdata_trainer::ptp::Ptp>(ptpdata_trainer::ptp::Ptp::NAMES);
        all_parse::<ptpdata_cache_store::EmbeddingDtype>(
            ptpdata_cache_store::EmbeddingDtype::NAMES,
        );
        all_parse::<ptpdata_sim::NutYaw>(ptpdata_sim::NutYaw::NAMES);
        all_parse::<ptpdata_sim::NoiseMode>(ptpdata_sim::NoiseMode::NAMES);
    }
}
