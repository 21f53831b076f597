//! Who a request is addressed to, and which web page sent it: a daemon on loopback
//! answers only requests addressed to a loopback name (a page that rebinds its own
//! DNS name to 127.0.0.1 reaches the port, but its requests still carry its name in
//! `Host`), and a request from a web page (`Origin`) runs only when that page is the
//! daemon's own (the dashboard) or listed in `server.cors_origins`. A browser stops a
//! cross-origin page's gRPC-Web call at its CORS preflight; this stops the call
//! itself, whatever the browser does, before it can start a frame.

use http::Uri;

use super::error::quoted;

/// What requests the daemon answers.
#[derive(Debug, Clone)]
pub struct OriginPolicy {
    /// The daemon listens on loopback: only loopback hosts are answered.
    pub loopback: bool,
    /// `server.cors_origins`: pages of other origins that may call (`*`: any).
    pub cors_origins: Vec<String>,
}

/// Whether `host` (a `Host` header or `:authority`, port optional) names this
/// machine's loopback interface.
fn is_loopback_host(host: &str) -> bool {
    let name = match host.strip_prefix('[') {
        // [::1]:50051
        Some(rest) => rest.split(']').next().unwrap_or(""),
        None => host.rsplit_once(':').map_or(host, |(name, _)| name),
    };
    let name = name.to_ascii_lowercase();
    name == "localhost"
        || name.ends_with(".localhost")
        || name
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// `host[:port]` with the scheme's default port made explicit, lowercase.
fn with_port(authority: &str, scheme_default: u16) -> String {
    let authority = authority.to_ascii_lowercase();
    let has_port = match authority.rfind(']') {
        Some(end) => authority[end..].contains(':'),
        None => authority.contains(':'),
    };
    if has_port {
        authority
    } else {
        format!("{authority}:{scheme_default}")
    }
}

impl OriginPolicy {
    /// Whether a request addressed to `host` from a page of `origin` (either absent
    /// when the client did not send it) may be answered; the refusal's reason if not.
    pub fn check(&self, host: Option<&str>, origin: Option<&str>) -> Result<(), String> {
        if self.loopback
            && let Some(host) = host
            && !is_loopback_host(host)
        {
            return Err(format!(
                "this daemon listens on loopback and answers only requests addressed to localhost, 127.0.0.1 or [::1], not {} (a web page whose name was pointed at this machine)",
                quoted(host)
            ));
        }
        let Some(origin) = origin else {
            return Ok(());
        };
        if self.cors_origins.iter().any(|o| o == "*" || o == origin) {
            return Ok(());
        }
        // The daemon's own page (the dashboard) is same-origin: its origin names the
        // host the request is addressed to.
        let same = origin.parse::<Uri>().ok().and_then(|uri| {
            let default = if uri.scheme_str() == Some("https") {
                443
            } else {
                80
            };
            let own = with_port(uri.authority()?.as_str(), default);
            Some(host.is_some_and(|h| with_port(h, default) == own))
        });
        if same == Some(true) {
            Ok(())
        } else {
            Err(format!(
                "requests from web pages of {} are not allowed: only the daemon's own dashboard and the origins in server.cors_origins may call it",
                quoted(origin)
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(loopback: bool, origins: &[&str]) -> OriginPolicy {
        OriginPolicy {
            loopback,
            cors_origins: origins.iter().map(|s| (*s).to_owned()).collect(),
        }
    }

    #[test]
    fn a_loopback_daemon_answers_only_loopback_hosts() {
        let p = policy(true, &[]);
        for host in [
            "127.0.0.1:50051",
            "localhost:50051",
            "LOCALHOST",
            "[::1]:50051",
            "127.1.2.3:8080",
            "dash.localhost:50051",
        ] {
            assert_eq!(p.check(Some(host), None), Ok(()), "{host}");
        }
        for host in [
            "evil.example:50051",
            "192.168.1.5:50051",
            "localhost.evil.example",
            "[2001:db8::1]:50051",
        ] {
            let e = p.check(Some(host), None).unwrap_err();
            assert!(e.contains("loopback"), "{host}: {e}");
        }
        // No host at all (a raw HTTP/1.0 client): nothing to check it against.
        assert_eq!(p.check(None, None), Ok(()));
        // Beyond loopback hosts are not checked (the lab's names are many).
        assert_eq!(policy(false, &[]).check(Some("scanner.lab"), None), Ok(()));
    }

    #[test]
    fn a_page_may_call_only_from_the_daemons_own_origin_or_a_listed_one() {
        let p = policy(true, &["https://dash.lab.example:8443"]);
        let host = Some("127.0.0.1:50051");
        assert_eq!(p.check(host, Some("http://127.0.0.1:50051")), Ok(()));
        assert_eq!(p.check(host, Some("https://dash.lab.example:8443")), Ok(()));
        for origin in [
            "http://evil.example:50051",
            "https://evil.example",
            "http://127.0.0.1:8080",
            "null",
        ] {
            let e = p.check(host, Some(origin)).unwrap_err();
            assert!(e.contains("server.cors_origins"), "{origin}: {e}");
        }
        // A rebinding page is addressed to its own name: refused by the host check.
        let e = p
            .check(
                Some("evil.example:50051"),
                Some("http://evil.example:50051"),
            )
            .unwrap_err();
        assert!(e.contains("loopback"), "{e}");
        // Default ports: an https page on 443 is the host without a port.
        let lan = policy(false, &[]);
        assert_eq!(
            lan.check(Some("scanner.lab"), Some("https://scanner.lab:443")),
            Ok(())
        );
        assert_eq!(
            policy(true, &["*"]).check(host, Some("https://any.example")),
            Ok(())
        );
    }
}
