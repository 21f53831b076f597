//! Who may do what (issue 4.3, 4.4): bearer tokens with roles, the control lease
//! between two clients with an admin's forced release, and TLS.

use crate::common;

use common::{TestDaemon, small};
use postfit::api::pb;
use postfit::api::pb::scanner_service_client::ScannerServiceClient;
use postfit::api::{Role, TokenSettings};
use postfit::config::RawSettings;
use tonic::Code;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

const OBSERVER: &str = "observer-secret-0123456789";
const OPERATOR: &str = "operator-secret-0123456789";
const OPERATOR2: &str = "operator2-secret-012345678";
const ADMIN: &str = "admin-secret-0123456789abc";

/// Sends `authorization: Bearer <token>` when it has one.
#[derive(Clone)]
struct Bearer(Option<&'static str>);

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut r: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(t) = self.0 {
            r.metadata_mut()
                .insert("authorization", format!("Bearer {t}").parse().unwrap());
        }
        Ok(r)
    }
}

type Client = ScannerServiceClient<InterceptedService<Channel, Bearer>>;

async fn client(d: &TestDaemon, token: Option<&'static str>) -> Client {
    ScannerServiceClient::with_interceptor(d.channel().await, Bearer(token))
}

fn tokens(raw: &mut RawSettings) {
    small(raw);
    let t = |name: &str, role, token: &str| TokenSettings {
        name: name.into(),
        role,
        token: token.into(),
    };
    raw.auth.tokens = vec![
        t("dashboard", Role::Observer, OBSERVER),
        t("afm", Role::Operator, OPERATOR),
        t("second-afm", Role::Operator, OPERATOR2),
        t("lab-admin", Role::Admin, ADMIN),
    ];
}

fn code<T>(r: Result<T, tonic::Status>) -> Code {
    match r {
        Ok(_) => Code::Ok,
        Err(s) => s.code(),
    }
}

#[tokio::test]
async fn each_role_may_do_what_it_is_for_and_no_more() {
    let d = TestDaemon::start(tokens).await;
    let (mut none, mut wrong) = (
        client(&d, None).await,
        client(&d, Some("not-a-token-at-all-xx")).await,
    );
    let (mut obs, mut op, mut admin) = (
        client(&d, Some(OBSERVER)).await,
        client(&d, Some(OPERATOR)).await,
        client(&d, Some(ADMIN)).await,
    );
    let get = pb::GetStatusRequest {};
    assert_eq!(code(none.get_status(get).await), Code::Unauthenticated);
    assert_eq!(code(wrong.get_status(get).await), Code::Unauthenticated);
    assert_eq!(code(obs.get_status(get).await), Code::Ok);
    assert_eq!(
        code(obs.watch_status(pb::WatchStatusRequest {}).await),
        Code::Ok
    );
    assert_eq!(
        code(none.watch_status(pb::WatchStatusRequest {}).await),
        Code::Unauthenticated
    );
    // Commands need operator.
    let denied = obs
        .start_prescan(pb::StartPrescanRequest::default())
        .await
        .unwrap_err();
    assert_eq!(denied.code(), Code::PermissionDenied);
    assert!(
        denied.message().contains("operator"),
        "{}",
        denied.message()
    );
    assert_eq!(
        code(
            obs.acquire_control(pb::AcquireControlRequest {
                holder: "x".into(),
                duration_s: 0.0
            })
            .await
        ),
        Code::PermissionDenied
    );
    // Settings need admin.
    let settings = pb::UpdateScanSettingsRequest {
        settings: Some(pb::ScanSettings {
            pixels: Some(16),
            ..Default::default()
        }),
        ..Default::default()
    };
    assert_eq!(
        code(op.update_scan_settings(settings.clone()).await),
        Code::PermissionDenied
    );
    assert_eq!(code(admin.update_scan_settings(settings).await), Code::Ok);
    // An operator runs a frame; the observer reads it.
    let mut events = obs
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let job = op
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap()
        .into_inner();
    let job = common::wait_job(&mut events, &job.id).await;
    assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    let frame = obs
        .get_frame(pb::GetFrameRequest {
            id: job.frame_id,
            include_pixels: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(frame.trace_um.len(), 16 * 8);
    // The simulator service is gated the same way.
    let mut sim_obs = pb::simulator_service_client::SimulatorServiceClient::with_interceptor(
        d.channel().await,
        Bearer(Some(OBSERVER)),
    );
    assert_eq!(
        code(sim_obs.set_drift(pb::SetDriftRequest::default()).await),
        Code::PermissionDenied
    );
    // Health and reflection are open (probes, `grpcurl list`).
    let mut health = tonic_health::pb::health_client::HealthClient::new(d.channel().await);
    assert!(
        health
            .check(tonic_health::pb::HealthCheckRequest {
                service: String::new()
            })
            .await
            .is_ok()
    );
    drop(events);
    d.stop().await;
}

#[tokio::test]
async fn a_lease_binds_a_second_client_until_released_or_forced_free_by_an_admin() {
    let d = TestDaemon::start(tokens).await;
    let (mut a, mut b, mut admin) = (
        client(&d, Some(OPERATOR)).await,
        client(&d, Some(OPERATOR2)).await,
        client(&d, Some(ADMIN)).await,
    );
    let lease = a
        .acquire_control(pb::AcquireControlRequest {
            holder: "afm-a".into(),
            duration_s: 0.0,
        })
        .await
        .unwrap()
        .into_inner();
    let expires = lease.expires_at.unwrap();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let left = expires.seconds as f64 + expires.nanos as f64 * 1e-9 - now;
    assert!(
        (8.0..=10.5).contains(&left),
        "a default lease lasts 10 s: {left}"
    );
    // B is refused, told who holds it; A (with its id) is not.
    let refused = b
        .start_prescan(pb::StartPrescanRequest::default())
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::FailedPrecondition);
    assert!(refused.message().contains("afm-a"), "{}", refused.message());
    assert_eq!(
        code(
            b.acquire_control(pb::AcquireControlRequest {
                holder: "afm-b".into(),
                duration_s: 0.0
            })
            .await
        ),
        Code::FailedPrecondition
    );
    let status = a
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.control_holder.as_deref(), Some("afm-a"));
    let renewed = a
        .renew_control(pb::RenewControlRequest {
            lease_id: lease.lease_id.clone(),
            duration_s: 60.0,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(renewed.expires_at.unwrap().seconds > expires.seconds);
    // B may not force it free; an admin may.
    let force = pb::ReleaseControlRequest {
        lease_id: String::new(),
        force: true,
    };
    let denied = b.release_control(force.clone()).await.unwrap_err();
    assert_eq!(denied.code(), Code::PermissionDenied);
    assert!(denied.message().contains("admin"), "{}", denied.message());
    admin.release_control(force).await.unwrap();
    assert_eq!(
        a.get_status(pb::GetStatusRequest {})
            .await
            .unwrap()
            .into_inner()
            .control_holder,
        None
    );
    // A's old lease is gone; B takes control.
    assert_eq!(
        code(
            a.renew_control(pb::RenewControlRequest {
                lease_id: lease.lease_id,
                duration_s: 0.0
            })
            .await
        ),
        Code::NotFound
    );
    let b_lease = b
        .acquire_control(pb::AcquireControlRequest {
            holder: "afm-b".into(),
            duration_s: 5.0,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        code(a.start_prescan(pb::StartPrescanRequest::default()).await),
        Code::FailedPrecondition
    );
    b.release_control(pb::ReleaseControlRequest {
        lease_id: b_lease.lease_id,
        force: false,
    })
    .await
    .unwrap();
    assert_eq!(
        code(a.start_prescan(pb::StartPrescanRequest::default()).await),
        Code::Ok
    );
    d.stop().await;
}

#[tokio::test]
async fn tls_serves_with_the_configured_certificate_and_refuses_plaintext() {
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (cert_path, key_path) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    let cert_pem = cert.cert.pem();
    std::fs::write(&cert_path, &cert_pem).unwrap();
    std::fs::write(&key_path, cert.signing_key.serialize_pem()).unwrap();
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.server.tls_cert = cert_path.clone();
        raw.server.tls_key = key_path.clone();
    })
    .await;
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(&cert_pem))
        .domain_name("localhost");
    let channel = Channel::from_shared(format!("https://{}", d.addr))
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let status = ScannerServiceClient::new(channel)
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.state, pb::ScannerState::Idle as i32);
    // A plaintext client gets nowhere.
    let plain = Channel::from_shared(format!("http://{}", d.addr))
        .unwrap()
        .connect()
        .await;
    let refused = match plain {
        Err(_) => true,
        Ok(channel) => ScannerServiceClient::new(channel)
            .get_status(pb::GetStatusRequest {})
            .await
            .is_err(),
    };
    assert!(refused, "a plaintext call reached a TLS daemon");
    // A client that does not trust the certificate gets nowhere either.
    let other = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let untrusted = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(other.cert.pem()))
        .domain_name("localhost");
    let attempt = Channel::from_shared(format!("https://{}", d.addr))
        .unwrap()
        .tls_config(untrusted)
        .unwrap()
        .connect()
        .await;
    let refused = match attempt {
        Err(_) => true,
        Ok(channel) => ScannerServiceClient::new(channel)
            .get_status(pb::GetStatusRequest {})
            .await
            .is_err(),
    };
    assert!(
        refused,
        "a client that does not trust the certificate got through"
    );
    d.stop().await;
}

/// The status of the next CONTROL_CHANGED event on `events` (others, a frame's
/// progress, are skipped), within a bound.
async fn next_control_event(events: &mut tonic::Streaming<pb::StatusEvent>) -> pb::Status {
    let wait = async {
        loop {
            let event = events.message().await.unwrap().expect("the stream ended");
            if event.kind == pb::EventKind::ControlChanged as i32 {
                return event.status.unwrap();
            }
        }
    };
    tokio::time::timeout(std::time::Duration::from_secs(30), wait)
        .await
        .expect("no CONTROL_CHANGED event within 30 s")
}

/// The holder the next CONTROL_CHANGED event reports; an unset holder has no expiry.
async fn next_control_change(events: &mut tonic::Streaming<pb::StatusEvent>) -> Option<String> {
    let status = next_control_event(events).await;
    assert_eq!(
        status.control_holder.is_some(),
        status.control_expires_at.is_some(),
        "{status:?}"
    );
    status.control_holder
}

#[tokio::test]
async fn every_status_follower_is_told_who_holds_control_as_it_changes() {
    let d = TestDaemon::start(tokens).await;
    let (mut obs, mut op, mut admin) = (
        client(&d, Some(OBSERVER)).await,
        client(&d, Some(OPERATOR)).await,
        client(&d, Some(ADMIN)).await,
    );
    let mut events = obs
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let first = events.message().await.unwrap().unwrap();
    assert_eq!(first.kind, pb::EventKind::Snapshot as i32);
    assert_eq!(first.status.unwrap().control_holder, None);
    let acquire = |holder: &str, duration_s| pb::AcquireControlRequest {
        holder: holder.into(),
        duration_s,
    };
    // Acquired, renewed, released.
    let lease = op
        .acquire_control(acquire("afm-a", 60.0))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        next_control_change(&mut events).await.as_deref(),
        Some("afm-a")
    );
    // A renewal: the same holder, told with its new expiry.
    let renewed = op
        .renew_control(pb::RenewControlRequest {
            lease_id: lease.lease_id.clone(),
            duration_s: 120.0,
        })
        .await
        .unwrap()
        .into_inner();
    let event = next_control_event(&mut events).await;
    assert_eq!(event.control_holder.as_deref(), Some("afm-a"));
    assert_eq!(event.control_expires_at, renewed.expires_at);
    op.release_control(pb::ReleaseControlRequest {
        lease_id: lease.lease_id,
        force: false,
    })
    .await
    .unwrap();
    assert_eq!(next_control_change(&mut events).await, None);
    // Freed by an admin.
    op.acquire_control(acquire("afm-b", 60.0)).await.unwrap();
    assert_eq!(
        next_control_change(&mut events).await.as_deref(),
        Some("afm-b")
    );
    admin
        .release_control(pb::ReleaseControlRequest {
            lease_id: String::new(),
            force: true,
        })
        .await
        .unwrap();
    assert_eq!(next_control_change(&mut events).await, None);
    // Expired, with nobody calling: the stream is told when it lapses.
    op.acquire_control(acquire("afm-c", 0.2)).await.unwrap();
    assert_eq!(
        next_control_change(&mut events).await.as_deref(),
        Some("afm-c")
    );
    assert_eq!(next_control_change(&mut events).await, None);
    drop(events);
    d.stop().await;
}
