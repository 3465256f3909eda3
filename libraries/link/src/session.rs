//! Opening a zenoh session from a [`ZenohConfig`]: plain TCP on loopback, mutual TLS
//! beyond it, and at the trainer an access control list that gives each car its own keys.

use fastrlap_core::config::{ZenohConfig, ZenohMode};
use zenoh::Wait;

use crate::{keys, pki};

/// Why a session could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("zenoh configuration {key}: {message}")]
    Config { key: &'static str, message: String },
    #[error(
        "[{table}] {what} over plain TCP, which anyone on that network can read and write. \
         Use tls/ endpoints with certificates: `fastrlap-trainer keygen` on the trainer, \
         `fastrlap-trainer enroll --car NAME --out DIR` for each car, then the tls = {{ ... }} \
         lines it prints (docs/link.md: \"A car and a trainer on two machines\"); or set \
         allow_insecure = true in [{table}] to accept the risk"
    )]
    Insecure { table: String, what: String },
    #[error("[{table}] has the tls/ endpoint {endpoint} but no tls = {{ root_ca, cert, key }}")]
    NoCertificate { table: String, endpoint: String },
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

/// Who may do what on a session's links.
pub enum Access<'a> {
    /// Any peer the link admits (a car's uplink reaching its trainer, `fastrlap estop`).
    Open,
    /// The trainer's: over TLS, each of `cars` may only put its steps and telemetry and
    /// read its acks, actors, e-stop orders and the trainer's status; the trainer's own
    /// certificate (`fastrlap estop`) may do anything. Everything else is refused.
    Cars(&'a [String]),
}

/// True for an address on this machine only: 127.0.0.0/8, ::1 and `localhost`.
fn is_loopback(host: &str) -> bool {
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// The host of an endpoint `proto/host:port[#params]`.
fn endpoint_host(endpoint: &str) -> Option<&str> {
    let (_, address) = endpoint.split_once('/')?;
    let address = address.split(['#', '?']).next().unwrap_or(address);
    Some(address.rsplit_once(':').map_or(address, |(h, _)| h))
}

/// Refuses links that leave this machine in the clear (unless `allow_insecure`), and
/// `tls/` endpoints without certificates; `table` names the config table in the error.
pub fn check_security(config: &ZenohConfig, table: &str) -> Result<(), SessionError> {
    let insecure = |what: String| SessionError::Insecure {
        table: table.to_string(),
        what,
    };
    let sides = [
        ("listens on", &config.listen),
        ("connects to", &config.connect),
    ];
    for (verb, endpoints) in sides {
        for endpoint in endpoints.iter() {
            let proto = endpoint.split_once('/').map_or("", |(p, _)| p);
            if proto == "tls" {
                if config.tls.is_none() {
                    return Err(SessionError::NoCertificate {
                        table: table.to_string(),
                        endpoint: endpoint.clone(),
                    });
                }
            } else if !config.allow_insecure && !endpoint_host(endpoint).is_some_and(is_loopback) {
                return Err(insecure(format!("{verb} {endpoint}")));
            }
        }
    }
    if config.multicast_scouting && config.tls.is_none() && !config.allow_insecure {
        return Err(insecure("finds peers by multicast scouting".into()));
    }
    Ok(())
}

/// The trainer's access control list for `cars` (zenoh's `access_control` table).
fn access_control(cars: &[String]) -> String {
    use serde_json::json;
    let mut rules = vec![json!({
        "id": "trainer",
        "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                     "reply", "liveliness_token", "declare_liveliness_subscriber",
                     "liveliness_query"],
        "flows": ["ingress", "egress"],
        "permission": "allow",
        "key_exprs": ["fastrlap/**"],
    })];
    let mut subjects = vec![json!({"id": "trainer", "cert_common_names": [pki::TRAINER_NAME]})];
    let mut policies = vec![json!({"rules": ["trainer"], "subjects": ["trainer"]})];
    for car in cars {
        let sent = [keys::steps(car), keys::telemetry(car)];
        let read = [
            keys::ack(car),
            keys::actor(car),
            keys::estop(car),
            keys::TRAINER_STATUS.to_string(),
        ];
        let rule = |id: &str, message: &str, flow: &str, keys: &[String]| {
            json!({
                "id": format!("{car}:{id}"),
                "messages": [message],
                "flows": [flow],
                "permission": "allow",
                "key_exprs": keys,
            })
        };
        let ids = ["put", "subscribe", "receive", "hear"].map(|id| format!("{car}:{id}"));
        rules.push(rule("put", "put", "ingress", &sent));
        rules.push(rule("subscribe", "declare_subscriber", "ingress", &read));
        rules.push(rule("receive", "put", "egress", &read));
        // The trainer's subscriptions to the car's keys, without which it sends nothing.
        rules.push(rule("hear", "declare_subscriber", "egress", &sent));
        subjects.push(json!({"id": format!("car:{car}"), "cert_common_names": [car]}));
        policies.push(json!({"rules": ids, "subjects": [format!("car:{car}")]}));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
    .to_string()
}

/// The zenoh configuration that `config` describes (paths already resolved).
pub fn zenoh_config(config: &ZenohConfig, access: &Access) -> Result<zenoh::Config, SessionError> {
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
        set("transport/link/tls/listen_certificate", path(&tls.cert))?;
        set("transport/link/tls/listen_private_key", path(&tls.key))?;
        set("transport/link/tls/connect_certificate", path(&tls.cert))?;
        set("transport/link/tls/connect_private_key", path(&tls.key))?;
        // Both sides show a certificate of the CA: the common name is who the peer is.
        set("transport/link/tls/enable_mtls", "true".into())?;
        if let Access::Cars(cars) = access {
            set("access_control", access_control(cars))?;
        }
    }
    Ok(z)
}

/// Opens a session after [`check_security`]; listening fails at once if the port is taken.
pub fn open(
    config: &ZenohConfig,
    table: &str,
    access: &Access,
) -> Result<zenoh::Session, SessionError> {
    check_security(config, table)?;
    let z = zenoh_config(config, access)?;
    zenoh::open(z).wait().map_err(|e| SessionError::Open {
        listen: config.listen.clone(),
        connect: config.connect.clone(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn zenoh(listen: &[&str], connect: &[&str]) -> ZenohConfig {
        ZenohConfig {
            mode: ZenohMode::Peer,
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            multicast_scouting: false,
            tls: None,
            allow_insecure: false,
        }
    }

    #[test]
    fn plain_tcp_beyond_loopback_is_refused_unless_allowed() {
        for ok in [
            zenoh(&["tcp/127.0.0.1:7447"], &[]),
            zenoh(&[], &["tcp/localhost:7447"]),
            zenoh(&["tcp/[::1]:7447"], &["tcp/127.0.0.2:1"]),
        ] {
            check_security(&ok, "trainer.zenoh").unwrap();
        }
        for bad in [
            zenoh(&["tcp/0.0.0.0:7447"], &[]),
            zenoh(&[], &["tcp/192.168.1.10:7447"]),
            zenoh(&["tcp/[::]:7447"], &[]),
            zenoh(&[], &["tcp/trainer.local:7447"]),
        ] {
            let e = check_security(&bad, "trainer.zenoh")
                .unwrap_err()
                .to_string();
            assert!(e.contains("[trainer.zenoh]"), "{e}");
            assert!(e.contains("fastrlap-trainer enroll"), "{e}");
            assert!(e.contains("allow_insecure = true"), "{e}");
            let allowed = ZenohConfig {
                allow_insecure: true,
                ..bad
            };
            check_security(&allowed, "trainer.zenoh").unwrap();
        }
        let scouting = ZenohConfig {
            multicast_scouting: true,
            ..zenoh(&[], &[])
        };
        assert!(check_security(&scouting, "uplink.zenoh").is_err());
    }

    #[test]
    fn a_tls_endpoint_needs_certificates() {
        let e = check_security(&zenoh(&[], &["tls/10.0.0.1:7447"]), "uplink.zenoh")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("tls/10.0.0.1:7447") && e.contains("[uplink.zenoh]"),
            "{e}"
        );
    }

    /// The list zenoh is given parses, and names each car's keys and nothing of another's.
    #[test]
    fn each_car_is_given_its_own_keys_only() {
        let acl: serde_json::Value =
            serde_json::from_str(&access_control(&["a".into(), "b".into()])).unwrap();
        assert_eq!(acl["default_permission"], "deny");
        for rule in acl["rules"].as_array().unwrap() {
            let id = rule["id"].as_str().unwrap();
            if let Some(car) = id.split(':').next().filter(|_| id.contains(':')) {
                for key in rule["key_exprs"].as_array().unwrap() {
                    let key = key.as_str().unwrap();
                    assert!(
                        key.starts_with(&format!("fastrlap/{car}/")) || key == keys::TRAINER_STATUS,
                        "{id}: {key}"
                    );
                }
            }
        }
        let mut z = zenoh(&["tls/127.0.0.1:7447"], &[]);
        z.tls = Some(fastrlap_core::config::TlsConfig {
            root_ca: "ca.crt".into(),
            cert: "t.crt".into(),
            key: "t.key".into(),
        });
        zenoh_config(&z, &Access::Cars(&["a".into()])).unwrap();
    }
}
