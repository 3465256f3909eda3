//! The trainer's certificate authority for zenoh's mutual TLS: one CA, one certificate for
//! the trainer and one per car. A certificate's common name says who the peer is, and the
//! trainer's access control ([`crate::session::Access`]) lets each car's name reach only
//! its own keys.

use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose, SanType,
};

/// The common name of the trainer's certificate (also what `fastrlap estop` presents).
pub const TRAINER_NAME: &str = "fastrlap-trainer";
const CA_NAME: &str = "fastrlap CA";
/// Certificates last this long; a car enrolled again gets a fresh one.
const VALID_DAYS: i64 = 3650;

#[derive(Debug, thiserror::Error)]
pub enum PkiError {
    #[error("{path} exists: nothing was written (--force replaces it)")]
    Exists { path: PathBuf },
    #[error("cannot read {path}: {error}")]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("cannot write {path}: {error}")]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("cannot make a certificate: {0}")]
    Certificate(#[from] rcgen::Error),
    #[error("{name:?} cannot be a car's name: {why}")]
    Name { name: String, why: &'static str },
}

/// The CA's files in the trainer's key folder.
#[derive(Debug, Clone)]
pub struct Authority {
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl Authority {
    /// `ca.crt` and `ca.key` in `dir`.
    pub fn in_dir(dir: &Path) -> Authority {
        Authority {
            cert: dir.join("ca.crt"),
            key: dir.join("ca.key"),
        }
    }

    pub fn exists(&self) -> bool {
        self.cert.exists() && self.key.exists()
    }

    /// A new CA; refuses to replace one (every certificate it signed would be void).
    pub fn create(&self) -> Result<(), PkiError> {
        refuse_existing(&[&self.cert, &self.key], false)?;
        let key = KeyPair::generate()?;
        let mut params = CertificateParams::new(Vec::<String>::new())?;
        params.distinguished_name.push(DnType::CommonName, CA_NAME);
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        validity(&mut params);
        let cert = params.self_signed(&key)?;
        write_file(&self.key, &key.serialize_pem(), 0o600, false)?;
        write_file(&self.cert, &cert.pem(), 0o644, false)
    }

    /// Signs a certificate for `name` and writes it and its new key; the trainer's is
    /// also a server certificate for `hosts` (names or addresses the cars connect to).
    pub fn issue(
        &self,
        name: &str,
        role: Role,
        cert_out: &Path,
        key_out: &Path,
        force: bool,
    ) -> Result<(), PkiError> {
        refuse_existing(&[cert_out, key_out], force)?;
        let ca_pem = read(&self.cert)?;
        let ca_key = KeyPair::from_pem(&read(&self.key)?).map_err(|e| PkiError::Invalid {
            path: self.key.clone(),
            message: format!("not the CA's private key: {e}"),
        })?;
        let issuer = Issuer::from_ca_cert_pem(&ca_pem, ca_key).map_err(|e| PkiError::Invalid {
            path: self.cert.clone(),
            message: format!("not a CA certificate: {e}"),
        })?;
        let mut params = CertificateParams::new(Vec::<String>::new())?;
        params.distinguished_name.push(DnType::CommonName, name);
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.use_authority_key_identifier_extension = true;
        match role {
            Role::Car => params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth],
            Role::Trainer { hosts } => {
                params.extended_key_usages = vec![
                    ExtendedKeyUsagePurpose::ServerAuth,
                    ExtendedKeyUsagePurpose::ClientAuth,
                ];
                for host in hosts {
                    params.subject_alt_names.push(match host.parse() {
                        Ok(ip) => SanType::IpAddress(ip),
                        Err(_) => SanType::DnsName(host.clone().try_into()?),
                    });
                }
            }
        }
        validity(&mut params);
        let key = KeyPair::generate()?;
        let cert = params.signed_by(&key, &issuer)?;
        write_file(key_out, &key.serialize_pem(), 0o600, force)?;
        write_file(cert_out, &cert.pem(), 0o644, force)
    }
}

/// What a certificate is for.
pub enum Role<'a> {
    /// A car: a TLS client only.
    Car,
    /// The trainer: the server the cars reach at `hosts`, and a client for `fastrlap estop`.
    Trainer { hosts: &'a [String] },
}

/// The hosts a trainer's certificate is valid for unless told: this machine by loopback
/// and by its host name.
pub fn default_trainer_hosts() -> Vec<String> {
    let mut hosts = vec!["localhost".to_string(), "127.0.0.1".into(), "::1".into()];
    if let Ok(name) = std::fs::read_to_string("/proc/sys/kernel/hostname") {
        let name = name.trim();
        if !name.is_empty() && !hosts.iter().any(|h| h == name) {
            hosts.push(name.to_string());
        }
    }
    hosts
}

/// A car's name becomes its certificate's common name and a zenoh key segment.
pub fn check_car_name(name: &str) -> Result<(), PkiError> {
    let bad = |why| {
        Err(PkiError::Name {
            name: name.to_string(),
            why,
        })
    };
    if name.is_empty() {
        return bad("it is empty");
    }
    if !name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return bad("only letters, digits, '-' and '_' may be in it");
    }
    if name == TRAINER_NAME || name == "trainer" {
        return bad("it is the trainer's");
    }
    Ok(())
}

/// Errors with the first of `paths` that exists, unless `force`.
pub fn refuse_existing(paths: &[&Path], force: bool) -> Result<(), PkiError> {
    if force {
        return Ok(());
    }
    match paths.iter().find(|p| p.exists()) {
        Some(p) => Err(PkiError::Exists {
            path: p.to_path_buf(),
        }),
        None => Ok(()),
    }
}

fn validity(params: &mut CertificateParams) {
    let now = time::OffsetDateTime::now_utc();
    // A day back: a car whose clock is a little behind still accepts a new certificate.
    params.not_before = now - time::Duration::days(1);
    params.not_after = now + time::Duration::days(VALID_DAYS);
}

fn read(path: &Path) -> Result<String, PkiError> {
    std::fs::read_to_string(path).map_err(|error| PkiError::Read {
        path: path.to_path_buf(),
        error,
    })
}

/// Writes `text` to `path` with `mode` (a new file, or a replaced one when `force`).
pub fn write_file(path: &Path, text: &str, mode: u32, force: bool) -> Result<(), PkiError> {
    let err = |error| PkiError::Write {
        path: path.to_path_buf(),
        error,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    if force {
        match std::fs::remove_file(path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(err(e)),
            _ => {}
        }
    }
    crate::files::create(path, text, mode).map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn keys_are_private_and_nothing_is_overwritten_without_force() {
        let dir = tempfile::tempdir().unwrap();
        let ca = Authority::in_dir(dir.path());
        ca.create().unwrap();
        assert!(matches!(ca.create(), Err(PkiError::Exists { .. })));
        let (cert, key) = (dir.path().join("a.crt"), dir.path().join("a.key"));
        ca.issue("a", Role::Car, &cert, &key, false).unwrap();
        let before = std::fs::read(&cert).unwrap();
        assert!(matches!(
            ca.issue("a", Role::Car, &cert, &key, false),
            Err(PkiError::Exists { .. })
        ));
        assert_eq!(std::fs::read(&cert).unwrap(), before);
        ca.issue("a", Role::Car, &cert, &key, true).unwrap();
        assert_ne!(std::fs::read(&cert).unwrap(), before);
        for k in [&key, &ca.key] {
            let mode = std::fs::metadata(k).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "{}", k.display());
        }
        let pem = std::fs::read_to_string(&cert).unwrap();
        assert!(pem.starts_with("-----BEGIN CERTIFICATE-----"), "{pem}");
    }

    #[test]
    fn car_names_that_are_not_key_segments_are_refused() {
        for bad in ["", "a/b", "a*", "trainer", TRAINER_NAME, "ä"] {
            assert!(check_car_name(bad).is_err(), "{bad:?}");
        }
        check_car_name("car-1_b").unwrap();
    }
}
