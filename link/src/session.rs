//! Opening a zenoh session from a [`ZenohConfig`].

use fastrlap_core::config::{ZenohConfig, ZenohMode};
use zenoh::Wait;

/// Why a session could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("zenoh configuration {key}: {message}")]
    Config { key: &'static str, message: String },
    #[error("cannot open a zenoh session (listen {listen:?}, connect {connect:?}): {message}")]
    Open {
        listen: Vec<String>,
        connect: Vec<String>,
        message: String,
    },
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// The zenoh configuration that `config` describes (paths already resolved).
pub fn zenoh_config(config: &ZenohConfig) -> Result<zenoh::Config, SessionError> {
    let mut z = zenoh::Config::default();
    let mut set = |key: &'static str, value: String| {
        z.insert_json5(key, &value)
            .map_err(|e| SessionError::Config {
                key,
                message: e.to_string(),
            })
    };
    let mode = match config.mode {
        ZenohMode::Peer => "peer",
        ZenohMode::Client => "client",
    };
    set("mode", format!("{mode:?}"))?;
    set("listen/endpoints", json_list(&config.listen))?;
    set("connect/endpoints", json_list(&config.connect))?;
    set(
        "scouting/multicast/enabled",
        config.multicast_scouting.to_string(),
    )?;
    if let Some(tls) = &config.tls {
        let path = |p: &std::path::Path| format!("{:?}", p.display().to_string());
        set("transport/link/tls/root_ca_certificate", path(&tls.root_ca))?;
        if let (Some(cert), Some(key)) = (&tls.cert, &tls.key) {
            set("transport/link/tls/listen_certificate", path(cert))?;
            set("transport/link/tls/listen_private_key", path(key))?;
            set("transport/link/tls/connect_certificate", path(cert))?;
            set("transport/link/tls/connect_private_key", path(key))?;
        }
    }
    Ok(z)
}

/// Opens a session; listening fails at once if the port is taken.
pub fn open(config: &ZenohConfig) -> Result<zenoh::Session, SessionError> {
    let z = zenoh_config(config)?;
    zenoh::open(z).wait().map_err(|e| SessionError::Open {
        listen: config.listen.clone(),
        connect: config.connect.clone(),
        message: e.to_string(),
    })
}
