//! `fastrlap-trainer keygen` and `enroll`: the trainer's keys (the actor signing key, a CA
//! and the trainer's certificate) and one car's bundle for mutual TLS.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use fastrlap_core::config::Config;
use fastrlap_link::pki::{self, Authority, Role};

/// The command line of `fastrlap-trainer keygen`.
#[derive(clap::Args, Debug, Clone)]
pub struct KeygenArgs {
    /// Configuration file [default: $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Secret signing key to write; the public key goes beside it as .pub, and the CA and
    /// the trainer's certificate into the same folder [default: the config's [trainer]
    /// signing_key].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// A name or address the cars reach the trainer at (repeatable); its certificate is
    /// valid for these and for localhost, 127.0.0.1, ::1 and this machine's host name.
    #[arg(long = "host")]
    pub hosts: Vec<String>,
    /// Replace the trainer's certificate (say, for another --host). The CA and the signing
    /// key are never replaced: every car would have to be enrolled again.
    #[arg(long)]
    pub force: bool,
}

/// The command line of `fastrlap-trainer enroll`.
#[derive(clap::Args, Debug, Clone)]
pub struct EnrollArgs {
    /// Configuration file: the CA is beside its [trainer] signing_key [default:
    /// $FASTRLAP_CONFIG or config/fastrlap.toml].
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The car's name: its certificate's common name, and the only fastrlap/NAME/... keys
    /// it may use.
    #[arg(long)]
    pub car: String,
    /// Folder for the car's bundle: NAME.crt, NAME.key, ca.crt and actor.pub.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace a bundle already in --out.
    #[arg(long)]
    pub force: bool,
}

/// What keygen leaves in the trainer's key folder.
struct TrainerKeys {
    signing_key: PathBuf,
    public_key: PathBuf,
    ca: Authority,
    cert: PathBuf,
    key: PathBuf,
}

impl TrainerKeys {
    fn of(signing_key: &Path) -> Result<TrainerKeys> {
        let dir = signing_key
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let stem = signing_key
            .file_stem()
            .and_then(|s| s.to_str())
            .context("the signing key needs a file name")?;
        Ok(TrainerKeys {
            signing_key: signing_key.to_path_buf(),
            public_key: dir.join(format!("{stem}.pub")),
            ca: Authority::in_dir(&dir),
            cert: dir.join("trainer.crt"),
            key: dir.join("trainer.key"),
        })
    }
}

fn absolute(p: &Path) -> String {
    std::path::absolute(p)
        .unwrap_or_else(|_| p.to_path_buf())
        .display()
        .to_string()
}

/// Writes whichever of the signing key pair, the CA and the trainer's certificate is
/// missing, and says which it kept.
pub fn keygen(args: KeygenArgs) -> Result<()> {
    let config = Config::load(args.config.as_deref())?;
    let out = args
        .out
        .unwrap_or_else(|| config.resolve(&config.trainer.signing_key));
    let keys = TrainerKeys::of(&out)?;
    let dir = keys.signing_key.parent().unwrap_or(Path::new("."));
    let said = |what: &str, path: &Path, made: bool| {
        println!(
            "{:<7} {what:<11} {}",
            if made { "created" } else { "kept" },
            path.display()
        );
    };
    match (keys.signing_key.exists(), keys.public_key.exists()) {
        (false, false) => {
            let stem = out.file_stem().and_then(|s| s.to_str()).unwrap_or("actor");
            fastrlap_link::signing::generate(dir, stem)?;
            said("signing key", &keys.signing_key, true);
        }
        (true, true) => said("signing key", &keys.signing_key, false),
        _ => bail!(
            "only one of {} and {} exists: restore the other, or remove both for a new pair \
             (cars will refuse actors until they have the new .pub)",
            keys.signing_key.display(),
            keys.public_key.display()
        ),
    }
    let ca_made = if keys.ca.exists() {
        false
    } else {
        pki::refuse_existing(&[&keys.ca.cert, &keys.ca.key], false)
            .context("half a CA is there: restore the other file, or remove both")?;
        keys.ca.create()?;
        true
    };
    said("CA", &keys.ca.cert, ca_made);
    let cert_there = keys.cert.exists() && keys.key.exists();
    if cert_there && !args.hosts.is_empty() && !args.force {
        bail!(
            "{} exists: --force replaces it with one for the --host given",
            keys.cert.display()
        );
    }
    if !cert_there || args.force || ca_made {
        let mut hosts = pki::default_trainer_hosts();
        for h in args.hosts {
            if !hosts.contains(&h) {
                hosts.push(h);
            }
        }
        keys.ca.issue(
            pki::TRAINER_NAME,
            Role::Trainer { hosts: &hosts },
            &keys.cert,
            &keys.key,
            true,
        )?;
        said("certificate", &keys.cert, true);
        println!("  valid for {}", hosts.join(", "));
    } else {
        said("certificate", &keys.cert, false);
    }
    println!(
        "\nThe .pub goes to each car ([uplink] public_key); `fastrlap-trainer enroll --car NAME \
         --out DIR` writes a car's whole bundle. For cars on the network, in this machine's \
         config:\n\n[trainer.zenoh]\nlisten = [\"tls/0.0.0.0:7447\"]\ntls = {{ root_ca = {:?}, \
         cert = {:?}, key = {:?} }}",
        absolute(&keys.ca.cert),
        absolute(&keys.cert),
        absolute(&keys.key)
    );
    Ok(())
}

/// Writes one car's bundle: its certificate and key, the CA certificate and the actor
/// public key.
pub fn enroll(args: EnrollArgs) -> Result<()> {
    pki::check_car_name(&args.car)?;
    let config = Config::load(args.config.as_deref())?;
    let keys = TrainerKeys::of(&config.resolve(&config.trainer.signing_key))?;
    if !keys.ca.exists() || !keys.public_key.exists() {
        bail!(
            "no CA and signing key in {}: run `fastrlap-trainer keygen` first",
            keys.ca.cert.parent().unwrap_or(Path::new(".")).display()
        );
    }
    let cert = args.out.join(format!("{}.crt", args.car));
    let key = args.out.join(format!("{}.key", args.car));
    let ca = args.out.join("ca.crt");
    let public = args.out.join("actor.pub");
    pki::refuse_existing(&[&cert, &key, &ca, &public], args.force)?;
    keys.ca
        .issue(&args.car, Role::Car, &cert, &key, args.force)?;
    let copy = |from: &Path, to: &Path| -> Result<()> {
        let text = std::fs::read_to_string(from)
            .with_context(|| format!("cannot read {}", from.display()))?;
        pki::write_file(to, &text, 0o644, args.force)?;
        Ok(())
    };
    copy(&keys.ca.cert, &ca)?;
    copy(&keys.public_key, &public)?;
    println!(
        "car {car}: {} (common name {car}), {} (mode 0600), {}, {}",
        cert.display(),
        key.display(),
        ca.display(),
        public.display(),
        car = args.car
    );
    println!(
        "\nCopy them into the car's config folder (the key readable by the services' user \
         only), then in its config:\n\n[uplink]\npublic_key = \"actor.pub\"\n\n[uplink.zenoh]\n\
         connect = [\"tls/TRAINER:7447\"]   # a --host of `fastrlap-trainer keygen`\ntls = {{ \
         root_ca = \"ca.crt\", cert = \"{car}.crt\", key = \"{car}.key\" }}\n\nand serve it \
         with `fastrlap-trainer serve --car {car}`.",
        car = args.car
    );
    Ok(())
}
