//! The connection to the daemon: the address as the user gave it, TLS when asked
//! for, the bearer token on every call, and the generated clients.

use std::path::Path;
use std::time::Duration;

use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

use super::error::CtlError;
use postfit_proto::scanner_service_client::ScannerServiceClient;
use postfit_proto::simulator_service_client::SimulatorServiceClient;

/// Largest message the CLI accepts: above the daemon's 96 MiB (a 2048 × 2048 frame).
pub const MAX_DECODING_BYTES: usize = 128 * 1024 * 1024;

/// How long connecting may take before the daemon counts as not there.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// Adds `authorization: Bearer <token>` to every request, when a token is given.
#[derive(Debug, Clone, Default)]
pub struct BearerToken {
    /// The header value, checked once when the connection is made.
    header: Option<MetadataValue<Ascii>>,
}

impl BearerToken {
    /// The interceptor for `token` (none: nothing is added).
    ///
    /// # Errors
    /// [`CtlError::Usage`] when the token cannot be sent as an HTTP header value.
    pub fn new(token: Option<&str>) -> Result<Self, CtlError> {
        let header = token
            .map(|t| {
                format!("Bearer {t}")
                    .parse::<MetadataValue<Ascii>>()
                    .map(|mut v| {
                        // Never shown by Debug, never put in the HPACK table.
                        v.set_sensitive(true);
                        v
                    })
                    .map_err(|_| {
                        CtlError::Usage(
                            "--token / POSTFIT_TOKEN holds characters an HTTP header cannot carry"
                                .into(),
                        )
                    })
            })
            .transpose()?;
        Ok(Self { header })
    }
}

impl Interceptor for BearerToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(header) = &self.header {
            request
                .metadata_mut()
                .insert("authorization", header.clone());
        }
        Ok(request)
    }
}

/// The channel every client shares, with the token interceptor.
pub type AuthChannel = InterceptedService<Channel, BearerToken>;

/// Clients of both services over one connection.
#[derive(Debug, Clone)]
pub struct Clients {
    /// `postfit.v1.ScannerService`.
    pub scanner: ScannerServiceClient<AuthChannel>,
    /// `postfit.v1.SimulatorService`.
    pub simulator: SimulatorServiceClient<AuthChannel>,
}

/// The daemon's port when `--addr` names none (postfitd's `server.listen` default).
pub const DEFAULT_PORT: u16 = 50051;

/// The address with a scheme and a port: `HOST:PORT` becomes `http://HOST:PORT`, or
/// `https://HOST:PORT` when a CA is given; a scheme given is kept; without a port,
/// [`DEFAULT_PORT`] (`localhost` is `http://localhost:50051`).
///
/// # Errors
/// [`CtlError::Usage`] for a scheme other than http/https, a CA with http://, a port
/// that is not a number in 1..=65535, or what is not a host.
pub fn normalize_addr(addr: &str, has_ca: bool) -> Result<String, CtlError> {
    use tonic::codegen::http::Uri;

    let given = addr.trim();
    let bad = |why: &str| {
        CtlError::Usage(format!(
            "--addr {given}: {why}; give HOST:PORT, http://HOST:PORT or https://HOST:PORT \
             (e.g. 127.0.0.1:{DEFAULT_PORT})"
        ))
    };
    let (scheme, rest) = match given.split_once("://") {
        Some((scheme, rest)) => (scheme.to_ascii_lowercase(), rest),
        None if has_ca => ("https".to_owned(), given),
        None => ("http".to_owned(), given),
    };
    match scheme.as_str() {
        "https" => {}
        "http" if has_ca => {
            return Err(CtlError::Usage(format!(
                "--ca is for an https:// daemon, but --addr is {given}"
            )));
        }
        "http" => {}
        other => return Err(bad(&format!("scheme {other}:// is neither http nor https"))),
    }
    // gRPC has no use for a path: `HOST:PORT/` is the daemon, anything longer a mistake.
    let authority = rest.strip_suffix('/').unwrap_or(rest);
    if authority.is_empty() {
        return Err(bad("no host"));
    }
    if authority.contains(['/', '?', '#', '@']) {
        return Err(bad("only a host and a port, no path or user"));
    }
    // The port, when one is written: digits after the last `:` outside `[…]`.
    let port_text = match authority.rfind(':') {
        Some(i) if !authority[i..].contains(']') => Some(&authority[i + 1..]),
        _ => None,
    };
    if let Some(port) = port_text {
        match port.parse::<u16>() {
            Ok(p) if p > 0 => {}
            _ => return Err(bad(&format!("port `{port}` is not a number in 1..=65535"))),
        }
    }
    let full = match port_text {
        Some(_) => format!("{scheme}://{authority}"),
        None => format!("{scheme}://{authority}:{DEFAULT_PORT}"),
    };
    let uri: Uri = full
        .parse()
        .map_err(|e| bad(&format!("not an address ({e})")))?;
    if uri.host().is_none_or(str::is_empty) {
        return Err(bad("no host"));
    }
    Ok(full)
}

/// What to do about a failure to talk to `addr`, when the transport's words say
/// (`reason`: the error and its sources); `has_ca`: `--ca` was given.
pub fn transport_hint(addr: &str, reason: &str, has_ca: bool) -> Option<String> {
    let https = addr.starts_with("https://");
    if reason.contains("UnknownIssuer") {
        return Some(if has_ca {
            "the server's certificate is not signed by the CA in --ca: give the CA that signed it"
                .into()
        } else {
            "the server's certificate is not signed by a CA this machine trusts: give the lab CA \
             with --ca FILE"
                .into()
        });
    }
    if reason.contains("NotValidForName") {
        return Some(
            "the server's certificate is not for this host name: use a name or IP address \
             its subjectAltName lists"
                .into(),
        );
    }
    if https && (reason.contains("InvalidContentType") || reason.contains("corrupt message")) {
        return Some(format!(
            "the server speaks plaintext, not TLS: use {} (and no --ca)",
            addr.replacen("https://", "http://", 1)
        ));
    }
    if reason.contains("grpc-status header missing") {
        return Some(format!(
            "{addr} answers plain HTTP, not gRPC: this looks like postfitd's metrics endpoint \
             (metrics.listen, default port 9464); the gRPC API is on server.listen (default \
             port {DEFAULT_PORT})"
        ));
    }
    None
}

/// The hint for plaintext sent to a TLS server.
fn tls_server_hint(addr: &str) -> String {
    format!(
        "the server speaks TLS: use {} and --ca FILE (the CA that signed its certificate)",
        addr.replacen("http://", "https://", 1)
    )
}

/// Whether the server at `addr` (`http://HOST:PORT`) speaks TLS: sent the HTTP/2
/// preface, a TLS server answers with a TLS alert record (content type 21, version
/// 3.x) where an HTTP/2 server sends frames. A bounded probe, made only to explain a
/// failed plaintext call.
async fn speaks_tls(addr: &str) -> bool {
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};

    let Ok(uri) = addr.parse::<tonic::codegen::http::Uri>() else {
        return false;
    };
    let Some(authority) = uri.authority() else {
        return false;
    };
    let host = authority
        .host()
        .trim_start_matches('[')
        .trim_end_matches(']');
    let port = authority.port_u16().unwrap_or(DEFAULT_PORT);
    let probe = async {
        let mut tcp = tokio::net::TcpStream::connect((host, port)).await.ok()?;
        tcp.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n")
            .await
            .ok()?;
        let mut head = [0u8; 2];
        tcp.read_exact(&mut head).await.ok()?;
        Some(head == [21, 3])
    };
    tokio::time::timeout(CONNECT_TIMEOUT, probe)
        .await
        .ok()
        .flatten()
        .unwrap_or(false)
}

/// The one-line error for a call that failed below gRPC (TLS on one side only, an
/// untrusted certificate, not a gRPC server), with what to do; other errors are kept.
/// For a plaintext call that broke, the server is probed for TLS ([`speaks_tls`]).
pub async fn diagnose(e: CtlError, addr: &str, has_ca: bool) -> CtlError {
    let (reason, rpc) = match e {
        CtlError::Connect {
            reason, hint: None, ..
        } => (reason, None),
        CtlError::Rpc(status) => {
            // Only a status made by tonic from a transport failure or from an answer
            // that was not gRPC, never one the daemon sent.
            let source = std::error::Error::source(&*status);
            if source.is_none() && !status.message().starts_with("grpc-status header missing") {
                return CtlError::Rpc(status);
            }
            let reason = match source.map(error_chain) {
                Some(chain) if chain.starts_with(status.message()) => chain,
                Some(chain) => format!("{}: {chain}", status.message()),
                None => status.message().to_owned(),
            };
            (reason, Some(status))
        }
        other => return other,
    };
    let mut hint = transport_hint(addr, &reason, has_ca);
    // Refused or unresolved: nothing listens there, no server to probe.
    let reached = !(reason.contains("tcp connect error") || reason.contains("dns error"));
    if hint.is_none() && reached && addr.starts_with("http://") && speaks_tls(addr).await {
        hint = Some(tls_server_hint(addr));
    }
    match (hint, rpc) {
        (None, Some(status)) => CtlError::Rpc(status),
        (hint, _) => CtlError::Connect {
            addr: addr.to_owned(),
            reason,
            hint,
        },
    }
}

/// Connects to the daemon at `addr` (see [`normalize_addr`]).
///
/// # Errors
/// [`CtlError::Usage`] for an address that is not a URI or a token that is not a
/// header value, [`CtlError::Io`] for a CA file that cannot be read,
/// [`CtlError::Connect`] (exit 14) when nothing answers there.
pub async fn connect(
    addr: &str,
    ca: Option<&Path>,
    token: Option<&str>,
) -> Result<Clients, CtlError> {
    let uri = normalize_addr(addr, ca.is_some())?;
    let auth = BearerToken::new(token)?;
    let mut endpoint = Endpoint::from_shared(uri.clone())
        .map_err(|e| CtlError::Usage(format!("--addr {uri} is not an address: {e}")))?
        .connect_timeout(CONNECT_TIMEOUT);
    if uri.starts_with("https://") {
        let tls = match ca {
            Some(path) => {
                let pem = std::fs::read(path).map_err(|e| CtlError::io(path, e))?;
                ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem))
            }
            None => ClientTlsConfig::new().with_native_roots(),
        };
        endpoint = endpoint
            .tls_config(tls)
            .map_err(|e| CtlError::Usage(format!("TLS for {uri}: {}", error_chain(&e))))?;
    }
    // Without a hint: [`diagnose`] adds one where the reason tells.
    let channel = endpoint.connect().await.map_err(|e| CtlError::Connect {
        addr: uri.clone(),
        reason: error_chain(&e),
        hint: None,
    })?;
    let channel = InterceptedService::new(channel, auth);
    Ok(Clients {
        scanner: ScannerServiceClient::new(channel.clone())
            .max_decoding_message_size(MAX_DECODING_BYTES),
        simulator: SimulatorServiceClient::new(channel)
            .max_decoding_message_size(MAX_DECODING_BYTES),
    })
}

/// An error with its sources, innermost last, without repeats: "transport error: tcp
/// connect error: Connection refused (os error 111)".
fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut parts: Vec<String> = vec![e.to_string()];
    let mut source = e.source();
    while let Some(s) = source {
        let text = s.to_string();
        if !parts.iter().any(|p| p.contains(&text)) {
            parts.push(text);
        }
        source = s.source();
    }
    parts.join(": ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_address_without_a_port_gets_the_daemons_and_a_bad_port_is_refused() {
        assert_eq!(
            normalize_addr("localhost", false).unwrap(),
            "http://localhost:50051"
        );
        assert_eq!(
            normalize_addr("https://scanner.lab", false).unwrap(),
            "https://scanner.lab:50051"
        );
        assert_eq!(
            normalize_addr("[::1]", false).unwrap(),
            "http://[::1]:50051"
        );
        assert_eq!(
            normalize_addr("http://127.0.0.1:6000/", false).unwrap(),
            "http://127.0.0.1:6000"
        );
        for bad in [
            "foo:bar",
            "foo:",
            "foo:0",
            "foo:70000",
            "http://h:1/x",
            "",
            "http://",
            ":50051",
        ] {
            match normalize_addr(bad, false) {
                Err(CtlError::Usage(m)) => assert!(m.contains("--addr"), "{bad}: {m}"),
                other => panic!("{bad}: {other:?}"),
            }
        }
        let Err(CtlError::Usage(m)) = normalize_addr("foo:bar", false) else {
            unreachable!()
        };
        assert!(m.contains("port `bar`"), "{m}");
    }

    #[test]
    fn addresses_get_a_scheme() {
        assert_eq!(
            normalize_addr("127.0.0.1:50051", false).unwrap(),
            "http://127.0.0.1:50051"
        );
        assert_eq!(
            normalize_addr("scanner.lab:443", true).unwrap(),
            "https://scanner.lab:443"
        );
        assert_eq!(
            normalize_addr("https://[::1]:6000", false).unwrap(),
            "https://[::1]:6000"
        );
        assert!(matches!(
            normalize_addr("http://h:1", true),
            Err(CtlError::Usage(_))
        ));
        assert!(matches!(
            normalize_addr("ftp://h:1", false),
            Err(CtlError::Usage(_))
        ));
    }

    #[test]
    fn the_token_goes_into_the_authorization_header() {
        let mut auth = BearerToken::new(Some("s3cret")).unwrap();
        let request = auth.call(tonic::Request::new(())).unwrap();
        assert_eq!(
            request.metadata().get("authorization").unwrap(),
            "Bearer s3cret"
        );
        let mut none = BearerToken::new(None).unwrap();
        let request = none.call(tonic::Request::new(())).unwrap();
        assert!(request.metadata().get("authorization").is_none());
        assert!(matches!(
            BearerToken::new(Some("a\nb")),
            Err(CtlError::Usage(_))
        ));
    }
}
