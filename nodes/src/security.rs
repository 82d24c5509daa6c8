//! DDS Security set up the ROS 2 (SROS2) way: `ROS_SECURITY_ENABLE`,
//! `ROS_SECURITY_STRATEGY`, `ROS_SECURITY_KEYSTORE`, the enclave (`--enclave`,
//! overridden by `ROS_SECURITY_ENCLAVE_OVERRIDE`) and the keystore layout
//! `<keystore>/enclaves/<enclave>/{identity_ca.cert.pem, cert.pem, key.pem,
//! permissions_ca.cert.pem, governance.p7s, permissions.p7s}`. Without
//! `ROS_SECURITY_ENABLE=true` nothing changes. See `docs/security.md`.
//!
//! The rules follow rcl's (`rcl/src/rcl/security.c`) and rmw_fastrtps':
//! - only the exact value `true` enables security, only `Enforce` enforces
//!   (anything else is Permissive);
//! - Enforce: a missing keystore, enclave folder or file is an error that
//!   names it; Permissive: the participant joins **without** security and a
//!   warning names what is missing;
//! - files that are present but invalid (bad signature, another CA, expired)
//!   are an error in both strategies: the participant is not created.
//!
//! [`ros::domain_participant`](crate::ros::domain_participant) applies it, so
//! every node and tool that creates its participant there is covered.

use std::path::{Path, PathBuf};

pub const ENV_ENABLE: &str = "ROS_SECURITY_ENABLE";
pub const ENV_STRATEGY: &str = "ROS_SECURITY_STRATEGY";
pub const ENV_KEYSTORE: &str = "ROS_SECURITY_KEYSTORE";
pub const ENV_ENCLAVE_OVERRIDE: &str = "ROS_SECURITY_ENCLAVE_OVERRIDE";

/// The enclave of a node given none (rcl's default).
pub const ROOT_ENCLAVE: &str = "/";

/// The security files of an enclave folder, in the order they are checked
/// (SROS2's names, `rmw_dds_common/src/security.cpp`).
pub const ENCLAVE_FILES: [&str; 6] = [
    "identity_ca.cert.pem",
    "cert.pem",
    "key.pem",
    "permissions_ca.cert.pem",
    "governance.p7s",
    "permissions.p7s",
];

/// `ROS_SECURITY_STRATEGY`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    /// A node without valid security files does not start.
    Enforce,
    /// A node whose security files are missing joins without security.
    Permissive,
}

impl Strategy {
    pub fn name(self) -> &'static str {
        match self {
            Strategy::Enforce => "Enforce",
            Strategy::Permissive => "Permissive",
        }
    }
}

/// What the environment and the enclave option ask of a participant.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum SecurityRequest {
    /// `ROS_SECURITY_ENABLE` is not `true`.
    #[default]
    Off,
    On {
        strategy: Strategy,
        /// `ROS_SECURITY_KEYSTORE` (`None`: unset or empty).
        keystore: Option<PathBuf>,
        /// Validated enclave name, e.g. `/lkmrl/policy`.
        enclave: String,
    },
}

/// What a participant actually uses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SecurityPlan {
    /// No DDS Security.
    Off,
    /// Permissive and something is missing: no DDS Security, and why.
    Fallback { reason: String },
    /// DDS Security with the files of `dir`.
    Enclave {
        strategy: Strategy,
        enclave: String,
        dir: PathBuf,
    },
}

/// A security set-up that cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SecurityError {
    #[error("bad enclave name {name:?}: {why} (an absolute name such as /lkmrl/policy)")]
    BadEnclave { name: String, why: &'static str },
    #[error(
        "{ENV_ENABLE}=true and {ENV_STRATEGY}=Enforce, but {ENV_KEYSTORE} is not set (the SROS2 \
         keystore folder, e.g. made by launch_scripts/make_keystore.sh)"
    )]
    NoKeystore,
    #[error(
        "enclave {enclave}: {path} is missing or unreadable ({why}); make the enclave with \
         launch_scripts/make_keystore.sh --enclave {enclave} KEYSTORE, or pick one with --enclave"
    )]
    Missing {
        enclave: String,
        path: PathBuf,
        why: String,
    },
}

/// The environment variables security reads (a seam for tests).
#[derive(Debug, Clone, Default)]
pub struct SecurityEnv {
    pub enable: Option<String>,
    pub strategy: Option<String>,
    pub keystore: Option<String>,
    pub enclave_override: Option<String>,
}

impl SecurityEnv {
    pub fn from_process() -> SecurityEnv {
        let get = |k: &str| std::env::var(k).ok();
        SecurityEnv {
            enable: get(ENV_ENABLE),
            strategy: get(ENV_STRATEGY),
            keystore: get(ENV_KEYSTORE),
            enclave_override: get(ENV_ENCLAVE_OVERRIDE),
        }
    }
}

impl SecurityRequest {
    /// From the process environment and the `--enclave` option.
    pub fn from_env(enclave: Option<&str>) -> Result<SecurityRequest, SecurityError> {
        SecurityRequest::resolve(&SecurityEnv::from_process(), enclave)
    }

    /// From `env` and the `--enclave` option: the override variable wins,
    /// then the option, then the root enclave `/`.
    pub fn resolve(
        env: &SecurityEnv,
        enclave: Option<&str>,
    ) -> Result<SecurityRequest, SecurityError> {
        if env.enable.as_deref() != Some("true") {
            return Ok(SecurityRequest::Off);
        }
        let strategy = match env.strategy.as_deref() {
            Some("Enforce") => Strategy::Enforce,
            _ => Strategy::Permissive,
        };
        let name = env
            .enclave_override
            .as_deref()
            .filter(|s| !s.is_empty())
            .or(enclave)
            .unwrap_or(ROOT_ENCLAVE);
        validate_enclave(name)?;
        let keystore = env
            .keystore
            .as_deref()
            .filter(|s| !s.trim().is_empty())
            .map(PathBuf::from);
        Ok(SecurityRequest::On {
            strategy,
            keystore,
            enclave: name.to_string(),
        })
    }

    pub fn is_on(&self) -> bool {
        matches!(self, SecurityRequest::On { .. })
    }

    /// What the participant uses: checks that the keystore, the enclave
    /// folder and its six files exist and can be read.
    pub fn plan(&self) -> Result<SecurityPlan, SecurityError> {
        let SecurityRequest::On {
            strategy,
            keystore,
            enclave,
        } = self
        else {
            return Ok(SecurityPlan::Off);
        };
        let found = match keystore {
            None => Err(SecurityError::NoKeystore),
            Some(ks) => {
                let dir = enclave_dir(ks, enclave);
                check_files(enclave, &dir).map(|()| dir)
            }
        };
        match (found, strategy) {
            (Ok(dir), _) => Ok(SecurityPlan::Enclave {
                strategy: *strategy,
                enclave: enclave.clone(),
                dir,
            }),
            (Err(e), Strategy::Permissive) => Ok(SecurityPlan::Fallback {
                reason: e.to_string(),
            }),
            (Err(e), Strategy::Enforce) => Err(e),
        }
    }
}

impl SecurityPlan {
    /// One line for the start-up log, e.g. `DDS Security Enforce, enclave
    /// /lkmrl/policy`.
    pub fn describe(&self) -> String {
        match self {
            SecurityPlan::Off => "no DDS Security".into(),
            SecurityPlan::Fallback { .. } => "no DDS Security (Permissive fallback)".into(),
            SecurityPlan::Enclave {
                strategy, enclave, ..
            } => format!("DDS Security {}, enclave {enclave}", strategy.name()),
        }
    }

    /// rustdds' configuration: the SROS2 file names in the enclave folder
    /// (an unencrypted key; HSM keys are not wired).
    pub fn config_files(
        &self,
    ) -> Option<ros2_client::dds::rustdds::DomainParticipantSecurityConfigFiles> {
        match self {
            SecurityPlan::Enclave { dir, .. } => Some(
                ros2_client::dds::rustdds::DomainParticipantSecurityConfigFiles::with_ros_default_names(
                    dir,
                    String::new(),
                ),
            ),
            _ => None,
        }
    }
}

/// `<keystore>/enclaves/<enclave without its leading />`.
pub fn enclave_dir(keystore: &Path, enclave: &str) -> PathBuf {
    let mut dir = keystore.join("enclaves");
    for part in enclave.split('/').filter(|p| !p.is_empty()) {
        dir.push(part);
    }
    dir
}

/// rcl's enclave names are absolute namespaces: `/`, or `/`-separated
/// parts of letters, digits and `_`, not starting with a digit.
pub fn validate_enclave(name: &str) -> Result<(), SecurityError> {
    let bad = |why| {
        Err(SecurityError::BadEnclave {
            name: name.to_string(),
            why,
        })
    };
    if name == ROOT_ENCLAVE {
        return Ok(());
    }
    let Some(rest) = name.strip_prefix('/') else {
        return bad("it must start with /");
    };
    for part in rest.split('/') {
        if part.is_empty() {
            return bad("empty part (// or a trailing /)");
        }
        if !part.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return bad("only letters, digits and _ between the /");
        }
        if part.starts_with(|c: char| c.is_ascii_digit()) {
            return bad("a part starts with a digit");
        }
    }
    Ok(())
}

fn check_files(enclave: &str, dir: &Path) -> Result<(), SecurityError> {
    let missing = |path: &Path, why: String| SecurityError::Missing {
        enclave: enclave.to_string(),
        path: path.to_path_buf(),
        why,
    };
    if !dir.is_dir() {
        return Err(missing(dir, "no such folder".into()));
    }
    for f in ENCLAVE_FILES {
        let path = dir.join(f);
        std::fs::File::open(&path).map_err(|e| missing(&path, e.to_string()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(enable: &str, strategy: &str, keystore: &str) -> SecurityEnv {
        SecurityEnv {
            enable: Some(enable.into()),
            strategy: Some(strategy.into()),
            keystore: Some(keystore.into()),
            enclave_override: None,
        }
    }

    #[test]
    fn only_the_exact_value_true_enables() {
        for v in ["", "1", "TRUE", "True", "yes", "false"] {
            let r = SecurityRequest::resolve(&env(v, "Enforce", "/ks"), Some("/a")).unwrap();
            assert_eq!(r, SecurityRequest::Off, "{v:?}");
        }
        assert_eq!(
            SecurityRequest::resolve(&SecurityEnv::default(), None).unwrap(),
            SecurityRequest::Off
        );
        assert!(
            SecurityRequest::resolve(&env("true", "Enforce", "/ks"), None)
                .unwrap()
                .is_on()
        );
    }

    #[test]
    fn only_enforce_enforces_and_the_override_wins() {
        let strategy = |s| match SecurityRequest::resolve(&env("true", s, "/ks"), None).unwrap() {
            SecurityRequest::On { strategy, .. } => strategy,
            SecurityRequest::Off => panic!("off"),
        };
        assert_eq!(strategy("Enforce"), Strategy::Enforce);
        for s in ["enforce", "Permissive", "", "ENFORCE"] {
            assert_eq!(strategy(s), Strategy::Permissive, "{s:?}");
        }
        let mut e = env("true", "Enforce", "/ks");
        let enclave = |e: &SecurityEnv, arg| match SecurityRequest::resolve(e, arg).unwrap() {
            SecurityRequest::On { enclave, .. } => enclave,
            SecurityRequest::Off => panic!("off"),
        };
        assert_eq!(enclave(&e, None), "/");
        assert_eq!(enclave(&e, Some("/lkmrl/policy")), "/lkmrl/policy");
        e.enclave_override = Some("/lkmrl/other".into());
        assert_eq!(enclave(&e, Some("/lkmrl/policy")), "/lkmrl/other");
    }

    #[test]
    fn enclave_names_are_absolute_namespaces() {
        for ok in ["/", "/lkmrl", "/lkmrl/policy", "/a_b/c9"] {
            validate_enclave(ok).unwrap();
        }
        for bad in [
            "",
            "lkmrl/policy",
            "/lkmrl/",
            "//a",
            "/a/../b",
            "/a b",
            "/9a",
            "/a/-b",
        ] {
            assert!(validate_enclave(bad).is_err(), "{bad:?}");
        }
        assert_eq!(
            enclave_dir(Path::new("/ks"), "/lkmrl/policy"),
            Path::new("/ks/enclaves/lkmrl/policy")
        );
        assert_eq!(enclave_dir(Path::new("ks"), "/"), Path::new("ks/enclaves"));
    }

    fn enclave_with(files: &[&str]) -> (PathBuf, PathBuf) {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let ks = std::env::temp_dir().join(format!(
            "lkmrl-security-test-{}-{}",
            std::process::id(),
            N.fetch_add(1, std::sync::atomic::Ordering::SeqCst)
        ));
        let dir = enclave_dir(&ks, "/lkmrl/policy");
        std::fs::create_dir_all(&dir).unwrap();
        for f in files {
            std::fs::write(dir.join(f), "x").unwrap();
        }
        (ks, dir)
    }

    #[test]
    fn enforce_names_the_missing_file_permissive_falls_back() {
        let (ks, dir) = enclave_with(&ENCLAVE_FILES[..4]);
        let request = |strategy| SecurityRequest::On {
            strategy,
            keystore: Some(ks.clone()),
            enclave: "/lkmrl/policy".into(),
        };
        let err = request(Strategy::Enforce).plan().unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains(&dir.join("governance.p7s").display().to_string()),
            "{text}"
        );
        match request(Strategy::Permissive).plan().unwrap() {
            SecurityPlan::Fallback { reason } => assert!(reason.contains("governance.p7s")),
            other => panic!("{other:?}"),
        }
        std::fs::write(dir.join("governance.p7s"), "x").unwrap();
        std::fs::write(dir.join("permissions.p7s"), "x").unwrap();
        assert_eq!(
            request(Strategy::Enforce).plan().unwrap(),
            SecurityPlan::Enclave {
                strategy: Strategy::Enforce,
                enclave: "/lkmrl/policy".into(),
                dir: dir.clone(),
            }
        );
        let other = SecurityRequest::On {
            strategy: Strategy::Enforce,
            keystore: Some(ks.clone()),
            enclave: "/lkmrl/nobody".into(),
        };
        assert!(other
            .plan()
            .unwrap_err()
            .to_string()
            .contains("no such folder"));
        let no_keystore = SecurityRequest::On {
            strategy: Strategy::Enforce,
            keystore: None,
            enclave: "/lkmrl/policy".into(),
        };
        assert_eq!(no_keystore.plan().unwrap_err(), SecurityError::NoKeystore);
        std::fs::remove_dir_all(ks).unwrap();
    }
}
