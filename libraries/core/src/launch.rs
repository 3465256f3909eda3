//! Service command lines as values. Each service's arguments are a public type in its
//! library: its `main` parses them, and whoever starts the service (the practice
//! supervisor, `fastrlap demo`, the tests, systemd units) builds the value and renders it
//! here, so a flag is spelled in one place.

use std::ffi::OsString;
use std::fmt::Display;
use std::path::{Path, PathBuf};

use crate::config::{Config, ConfigError};

/// A service's arguments.
pub trait ServiceArgs {
    /// The binary that takes them.
    const BINARY: &'static str;
    /// The command line (without the binary) that parses back into this value.
    fn to_args(&self) -> Vec<OsString>;
}

/// The configuration file and the car in it: the two arguments that every command and
/// service of the car takes, flattened into each one's arguments.
#[derive(clap::Args, Debug, Clone, PartialEq)]
pub struct CarArgs {
    /// Configuration file [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Car name: its [cars.NAME] table of the config, and its topics fastrlap/NAME/...
    #[arg(long, default_value = "sim")]
    pub car: String,
}

impl CarArgs {
    /// The given car of the given file.
    pub fn new(config: Option<PathBuf>, car: &str) -> CarArgs {
        CarArgs {
            config,
            car: car.to_string(),
        }
    }

    /// The configuration these arguments name (the car's table is looked up by
    /// [`Config::car`], where the caller needs it).
    pub fn load(&self) -> Result<Config, ConfigError> {
        Config::load(self.config.as_deref())
    }
}

impl Default for CarArgs {
    /// The simulated car of the default configuration, as the command line's defaults.
    fn default() -> CarArgs {
        CarArgs::new(None, "sim")
    }
}

/// Builds a command line flag by flag; paths stay `OsString`s, so no path is refused for
/// not being UTF-8.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct CommandLine(Vec<OsString>);

impl CommandLine {
    pub fn new() -> CommandLine {
        CommandLine::default()
    }

    /// A word as it is (a subcommand).
    pub fn word(mut self, word: &str) -> Self {
        self.0.push(word.into());
        self
    }

    /// `--name` when `on`.
    pub fn flag(mut self, name: &str, on: bool) -> Self {
        if on {
            self.0.push(format!("--{name}").into());
        }
        self
    }

    /// `--name VALUE`.
    pub fn value(mut self, name: &str, value: impl Display) -> Self {
        self.0.push(format!("--{name}").into());
        self.0.push(value.to_string().into());
        self
    }

    /// `--name VALUE` when there is one.
    pub fn value_opt(self, name: &str, value: Option<impl Display>) -> Self {
        match value {
            Some(v) => self.value(name, v),
            None => self,
        }
    }

    /// `--name VALUE` for each value.
    pub fn values<D: Display>(self, name: &str, values: impl IntoIterator<Item = D>) -> Self {
        values.into_iter().fold(self, |c, v| c.value(name, v))
    }

    /// `--name PATH`.
    pub fn path(mut self, name: &str, path: &Path) -> Self {
        self.0.push(format!("--{name}").into());
        self.0.push(path.as_os_str().to_owned());
        self
    }

    /// `--name PATH` when there is one.
    pub fn path_opt(self, name: &str, path: Option<&Path>) -> Self {
        match path {
            Some(p) => self.path(name, p),
            None => self,
        }
    }

    /// `--config PATH` when there is one, and `--car NAME`.
    pub fn car(self, args: &CarArgs) -> Self {
        self.path_opt("config", args.config.as_deref())
            .value("car", &args.car)
    }

    pub fn build(self) -> Vec<OsString> {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_flags_values_and_paths_in_order() {
        let args = CommandLine::new()
            .word("serve")
            .value("car", "sim")
            .flag("lockstep", true)
            .flag("eval", false)
            .value_opt("seed", Some(3))
            .value_opt("laps", None::<u32>)
            .path("out", Path::new("/tmp/a b"))
            .values("listen", ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"])
            .build();
        let words: Vec<&str> = args.iter().map(|a| a.to_str().unwrap()).collect();
        assert_eq!(
            words,
            [
                "serve",
                "--car",
                "sim",
                "--lockstep",
                "--seed",
                "3",
                "--out",
                "/tmp/a b",
                "--listen",
                "tcp/127.0.0.1:1",
                "--listen",
                "tcp/127.0.0.1:2"
            ]
        );
    }

    #[test]
    fn car_args_render_and_parse_back() {
        #[derive(clap::Parser, Debug, PartialEq)]
        struct Command {
            #[command(flatten)]
            target: CarArgs,
        }
        use clap::Parser;
        for target in [
            CarArgs::default(),
            CarArgs::new(Some(PathBuf::from("/etc/fastrlap/fastrlap.toml")), "car-1"),
        ] {
            let line = CommandLine::new().car(&target).build();
            let parsed = Command::try_parse_from(std::iter::once("x".into()).chain(line)).unwrap();
            assert_eq!(parsed.target, target);
        }
    }
}
