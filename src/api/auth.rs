//! Bearer-token authentication and role-based authorisation, as a tower layer in front
//! of every service.
//!
//! Each configured token has a role: `observer` (reads and streams), `operator` (also
//! commands: jobs, fits, the lease, faults, the simulator), `admin` (also scan settings
//! and forcing a lease free). A call carries `authorization: Bearer <token>`; the layer
//! finds the method's role ([`required_role`]) and answers `UNAUTHENTICATED` (no or
//! unknown token) or `PERMISSION_DENIED` (too low a role) before any handler runs.
//! Tokens are compared as SHA-256 digests in constant time, over every entry, and are
//! never logged (only the entry's name is). Health and reflection stay open, so probes
//! and `grpcurl list` work without a token; they reveal nothing about the scanner.
//!
//! With no tokens configured, every caller is an anonymous admin.

use std::sync::Arc;
use std::task::{Context, Poll};

use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tonic::Status;

use super::settings::{Role, TokenSettings};

/// Who called, as the auth layer found: put in every request's extensions.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    /// The token's name (`anonymous` with auth off).
    pub name: String,
    /// What it may do.
    pub role: Role,
}

impl Caller {
    /// The caller of `request`; an observer when the layer did not run (fail closed).
    pub fn of<T>(request: &tonic::Request<T>) -> Caller {
        request
            .extensions()
            .get::<Caller>()
            .cloned()
            .unwrap_or_else(|| Caller {
                name: "unknown".into(),
                role: Role::Observer,
            })
    }

    fn anonymous() -> Caller {
        Caller {
            name: "anonymous".into(),
            role: Role::Admin,
        }
    }
}

/// One accepted token, kept as its digest.
struct Entry {
    name: String,
    role: Role,
    digest: [u8; 32],
}

/// The configured tokens.
pub struct Auth {
    entries: Vec<Entry>,
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names: Vec<&str> = self.entries.iter().map(|e| e.name.as_str()).collect();
        f.debug_struct("Auth").field("tokens", &names).finish()
    }
}

fn digest(token: &[u8]) -> [u8; 32] {
    Sha256::digest(token).into()
}

impl Auth {
    /// Auth over `tokens`; none = off.
    pub fn new(tokens: &[TokenSettings]) -> Self {
        Self {
            entries: tokens
                .iter()
                .map(|t| Entry {
                    name: t.name.clone(),
                    role: t.role,
                    digest: digest(t.token.as_bytes()),
                })
                .collect(),
        }
    }

    /// Whether tokens are required.
    pub fn enabled(&self) -> bool {
        !self.entries.is_empty()
    }

    /// The caller presenting `authorization` (the header's value) for `path`.
    ///
    /// # Errors
    /// UNAUTHENTICATED without a known bearer token; PERMISSION_DENIED when its role
    /// is below what `path` needs.
    pub fn check(&self, path: &str, authorization: Option<&[u8]>) -> Result<Caller, Status> {
        let Some(needed) = required_role(path) else {
            return Ok(Caller::anonymous());
        };
        if !self.enabled() {
            return Ok(Caller::anonymous());
        }
        let token = authorization
            .and_then(|h| {
                let h = std::str::from_utf8(h).ok()?;
                let (scheme, token) = h.split_once(' ')?;
                scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
            })
            .filter(|t| !t.is_empty())
            .ok_or_else(|| {
                Status::unauthenticated(
                    "this daemon needs a token: send `authorization: Bearer <token>` metadata (postfitctl --token or POSTFIT_TOKEN)",
                )
            })?;
        let presented = digest(token.as_bytes());
        // Look at every entry, so the time taken does not tell which one matched.
        let mut found: Option<&Entry> = None;
        for entry in &self.entries {
            if bool::from(entry.digest.ct_eq(&presented)) {
                found = Some(entry);
            }
        }
        let entry = found.ok_or_else(|| {
            tracing::warn!(%path, "refused a call with an unknown token");
            Status::unauthenticated("the token is not known to this daemon")
        })?;
        if entry.role < needed {
            tracing::warn!(%path, caller = %entry.name, role = ?entry.role, "refused a call above the caller's role");
            return Err(Status::permission_denied(format!(
                "{path} needs the {} role; the token {:?} has {}",
                role_name(needed),
                entry.name,
                role_name(entry.role)
            )));
        }
        Ok(Caller {
            name: entry.name.clone(),
            role: entry.role,
        })
    }
}

/// A role as it is written in the configuration.
pub fn role_name(role: Role) -> &'static str {
    match role {
        Role::Observer => "observer",
        Role::Operator => "operator",
        Role::Admin => "admin",
    }
}

/// The role a gRPC method needs; `None` for the open services (health, reflection).
/// Unknown methods of the postfit services need admin (deny by default).
pub fn required_role(path: &str) -> Option<Role> {
    let Some((service, method)) = path.trim_start_matches('/').split_once('/') else {
        // Not a gRPC path: deny by default (tonic would not route it anyway).
        return Some(Role::Admin);
    };
    match service {
        "postfit.v1.ScannerService" => Some(match method {
            "GetStatus"
            | "GetIdentity"
            | "WatchStatus"
            | "WatchTelemetry"
            | "GetScanSettings"
            | "PreviewScanSettings"
            | "GetPrescan"
            | "GetFit"
            | "WatchFrame"
            | "GetFrame"
            | "GetFramePreview"
            | "ListFrames"
            | "GetJob" => Role::Observer,
            "StartPrescan" | "SetFit" | "StartFrame" | "CancelJob" | "AcquireControl"
            | "RenewControl" | "ReleaseControl" | "ClearFault" => Role::Operator,
            _ => Role::Admin,
        }),
        "postfit.v1.SimulatorService" => Some(match method {
            "GetFrameTruth" => Role::Observer,
            "InjectFault" | "SetDrift" | "AdvanceClock" => Role::Operator,
            _ => Role::Admin,
        }),
        "grpc.health.v1.Health"
        | "grpc.reflection.v1.ServerReflection"
        | "grpc.reflection.v1alpha.ServerReflection" => None,
        _ => Some(Role::Admin),
    }
}

/// The tower layer that runs [`Auth::check`] on every request.
#[derive(Debug, Clone)]
pub struct AuthLayer {
    auth: Arc<Auth>,
}

impl AuthLayer {
    /// The layer over `auth`.
    pub fn new(auth: Arc<Auth>) -> Self {
        Self { auth }
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = AuthService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        AuthService {
            inner,
            auth: self.auth.clone(),
        }
    }
}

/// The service of [`AuthLayer`].
#[derive(Debug, Clone)]
pub struct AuthService<S> {
    inner: S,
    auth: Arc<Auth>,
}

impl<S, B, R> tower::Service<http::Request<B>> for AuthService<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<R>>,
    S::Future: Send + 'static,
    R: Default,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = futures_util::future::Either<
        S::Future,
        std::future::Ready<Result<http::Response<R>, S::Error>>,
    >;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<B>) -> Self::Future {
        // CORS preflights carry no credentials; the CORS layer outside answers them.
        let checked = self.auth.check(
            request.uri().path(),
            request
                .headers()
                .get(http::header::AUTHORIZATION)
                .map(|v| v.as_bytes()),
        );
        match checked {
            Ok(caller) => {
                // An audit line for every command (a call that needs more than the
                // observer role): who, what, from where. Reads are not logged.
                let path = request.uri().path();
                if required_role(path).is_some_and(|r| r > Role::Observer) {
                    let peer = super::connections::peer(&request)
                        .map_or_else(|| "unknown".to_owned(), |p| p.to_string());
                    tracing::info!(caller = %caller.name, %path, %peer, "command");
                }
                request.extensions_mut().insert(caller);
                futures_util::future::Either::Left(self.inner.call(request))
            }
            Err(status) => {
                futures_util::future::Either::Right(std::future::ready(Ok(status.into_http::<R>())))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn auth() -> Auth {
        let t = |name: &str, role, token: &str| TokenSettings {
            name: name.into(),
            role,
            token: token.into(),
        };
        Auth::new(&[
            t("dash", Role::Observer, "observer-token-0123456789"),
            t("afm", Role::Operator, "operator-token-0123456789"),
            t("lab", Role::Admin, "admin-token-0123456789abc"),
        ])
    }

    #[test]
    fn roles_gate_methods_by_the_table() {
        let a = auth();
        let call = |path: &str, token: &str| {
            a.check(path, Some(format!("Bearer {token}").as_bytes()))
                .map(|c| c.role)
                .map_err(|s| s.code())
        };
        let status = "/postfit.v1.ScannerService/GetStatus";
        let frame = "/postfit.v1.ScannerService/StartFrame";
        let settings = "/postfit.v1.ScannerService/UpdateScanSettings";
        assert_eq!(
            call(status, "observer-token-0123456789"),
            Ok(Role::Observer)
        );
        assert_eq!(
            call(frame, "observer-token-0123456789"),
            Err(tonic::Code::PermissionDenied)
        );
        assert_eq!(call(frame, "operator-token-0123456789"), Ok(Role::Operator));
        assert_eq!(
            call(settings, "operator-token-0123456789"),
            Err(tonic::Code::PermissionDenied)
        );
        assert_eq!(call(settings, "admin-token-0123456789abc"), Ok(Role::Admin));
        assert_eq!(
            call(status, "admin-token-0123456789abX"),
            Err(tonic::Code::Unauthenticated)
        );
        assert_eq!(
            a.check(status, None).map_err(|s| s.code()),
            Err(tonic::Code::Unauthenticated)
        );
        assert_eq!(
            a.check(status, Some(b"Basic b2JzZXJ2ZXI="))
                .map_err(|s| s.code()),
            Err(tonic::Code::Unauthenticated)
        );
        // Open: health and reflection.
        assert!(a.check("/grpc.health.v1.Health/Check", None).is_ok());
        assert!(
            a.check(
                "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
                None
            )
            .is_ok()
        );
        // Unknown postfit methods need admin.
        assert_eq!(
            call(
                "/postfit.v1.ScannerService/Nope",
                "operator-token-0123456789"
            ),
            Err(tonic::Code::PermissionDenied)
        );
        // Not a gRPC path at all: denied too.
        assert_eq!(
            call("/nonsense", "operator-token-0123456789"),
            Err(tonic::Code::PermissionDenied)
        );
    }

    #[test]
    fn every_method_of_the_contract_has_a_deliberate_role() {
        // Every RPC in the descriptor is named in the table (none falls to the
        // deny-by-default arm by accident).
        use prost::Message;
        let set =
            prost_types::FileDescriptorSet::decode(super::super::pb::FILE_DESCRIPTOR_SET).unwrap();
        let mut seen = 0;
        for file in &set.file {
            for service in &file.service {
                for method in &service.method {
                    let path = format!("/{}.{}/{}", file.package(), service.name(), method.name());
                    let role = required_role(&path);
                    assert!(
                        role.is_some_and(|r| r < Role::Admin)
                            || method.name() == "UpdateScanSettings",
                        "{path} falls to admin by default"
                    );
                    seen += 1;
                }
            }
        }
        assert!(seen >= 23, "{seen} methods");
    }

    #[test]
    fn no_tokens_means_everyone_is_admin_and_debug_hides_tokens() {
        let off = Auth::new(&[]);
        let caller = off
            .check("/postfit.v1.ScannerService/UpdateScanSettings", None)
            .unwrap();
        assert_eq!(caller.role, Role::Admin);
        let shown = format!("{:?}", auth());
        assert!(!shown.contains("token-0123"), "{shown}");
        let settings = TokenSettings {
            name: "x".into(),
            role: Role::Admin,
            token: "secret-secret-secret".into(),
        };
        assert!(!format!("{settings:?}").contains("secret-secret"));
    }
}
