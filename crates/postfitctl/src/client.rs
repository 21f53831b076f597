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

/// The address with a scheme: `HOST:PORT` becomes `http://HOST:PORT`, or
/// `https://HOST:PORT` when a CA is given; an address with a scheme is kept.
///
/// # Errors
/// [`CtlError::Usage`] for a scheme other than http/https, or a CA with http://.
pub fn normalize_addr(addr: &str, has_ca: bool) -> Result<String, CtlError> {
    let addr = addr.trim();
    let full = if addr.contains("://") {
        addr.to_owned()
    } else if has_ca {
        format!("https://{addr}")
    } else {
        format!("http://{addr}")
    };
    let scheme = full.split("://").next().unwrap_or_default();
    match scheme {
        "https" => Ok(full),
        "http" if has_ca => Err(CtlError::Usage(format!(
            "--ca is for an https:// daemon, but --addr is {full}"
        ))),
        "http" => Ok(full),
        other => Err(CtlError::Usage(format!(
            "--addr {full}: scheme {other}:// is neither http nor https"
        ))),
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
    let channel = endpoint.connect().await.map_err(|e| CtlError::Connect {
        addr: uri.clone(),
        reason: error_chain(&e),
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
