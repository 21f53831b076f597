//! Canonical proto3 JSON of the API's messages, as grpcurl prints it with
//! `-emit-defaults`: lowerCamelCase names, enums by name, 64-bit integers as strings,
//! `Timestamp` in RFC 3339, NaN as `"NaN"`; proto3 `optional` fields that are unset
//! are left out, every other field is present.
//!
//! The generated types know nothing of JSON; the message is re-read as a
//! `prost_reflect::DynamicMessage` over the crate's own descriptor set
//! ([`postfit_proto::FILE_DESCRIPTOR_SET`]), which serialises by the proto3 mapping.

use prost_reflect::{DescriptorPool, DynamicMessage, SerializeOptions};

use postfit_proto as pb;

/// A generated message with its fully qualified proto name.
pub trait ProtoName: prost::Message {
    /// `postfit.v1.Status`, …
    const NAME: &'static str;
}

macro_rules! proto_names {
    ($($ty:ident),* $(,)?) => {
        $(impl ProtoName for pb::$ty {
            const NAME: &'static str = concat!("postfit.v1.", stringify!($ty));
        })*
    };
}

proto_names!(
    Status,
    Identity,
    StatusEvent,
    TelemetryBatch,
    ScanSettings,
    ScanSettingsPreview,
    Job,
    Fit,
    Prescan,
    FrameLine,
    Frame,
    ListFramesResponse,
    ControlLease,
    ReleaseControlResponse,
    InjectFaultResponse,
    SetDriftResponse,
    AdvanceClockResponse,
    FrameTruth,
);

/// Turns messages into JSON.
#[derive(Debug, Clone)]
pub struct Json {
    /// The descriptors of `proto/postfit/v1` and its imports.
    pool: DescriptorPool,
    /// Defaults emitted, the rest canonical.
    options: SerializeOptions,
}

impl Json {
    /// Loads the crate's descriptor set.
    ///
    /// # Panics
    /// Never for a crate built by its `build.rs`: the descriptor set is compiled in.
    pub fn new() -> Self {
        let pool = DescriptorPool::decode(pb::FILE_DESCRIPTOR_SET)
            .expect("the compiled-in descriptor set decodes");
        Self {
            pool,
            options: SerializeOptions::new().skip_default_fields(false),
        }
    }

    /// `message` as a JSON value.
    ///
    /// # Panics
    /// Never for the generated types: their names and encodings come from the same
    /// descriptor set.
    pub fn value<M: ProtoName>(&self, message: &M) -> serde_json::Value {
        let dynamic = self.dynamic(message);
        dynamic
            .serialize_with_options(serde_json::value::Serializer, &self.options)
            .expect("a message serialises to a JSON value")
    }

    /// `message` as one line of JSON, fields in the proto file's order (as grpcurl
    /// prints them).
    ///
    /// # Panics
    /// As [`Json::value`].
    pub fn line<M: ProtoName>(&self, message: &M) -> String {
        let mut out = serde_json::Serializer::new(Vec::new());
        self.dynamic(message)
            .serialize_with_options(&mut out, &self.options)
            .expect("a message serialises to JSON");
        String::from_utf8(out.into_inner()).expect("serde_json writes UTF-8")
    }

    /// `message` re-read over its descriptor.
    fn dynamic<M: ProtoName>(&self, message: &M) -> DynamicMessage {
        let descriptor = self
            .pool
            .get_message_by_name(M::NAME)
            .unwrap_or_else(|| panic!("{} is in the descriptor set", M::NAME));
        DynamicMessage::decode(descriptor, message.encode_to_vec().as_slice())
            .expect("a generated message decodes with its own descriptor")
    }
}

impl Default for Json {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_print_as_canonical_proto3_json() {
        let json = Json::new();
        let status = pb::Status {
            state: pb::ScannerState::Idle as i32,
            frames_completed: 3,
            device: Some(pb::DeviceInfo {
                kind: "simulator".into(),
                sample_rate_hz: 100_000.0,
                ..Default::default()
            }),
            ..Default::default()
        };
        let v = json.value(&status);
        assert_eq!(v["state"], "SCANNER_STATE_IDLE");
        assert_eq!(v["framesCompleted"], "3", "uint64 as a string");
        assert_eq!(v["device"]["sampleRateHz"], 100_000.0);
        assert_eq!(v["device"]["clock"], "CLOCK_KIND_UNSPECIFIED");
        assert_eq!(v["maxLatenessS"], 0.0, "defaults are emitted");
        assert!(v.get("job").is_none(), "an unset optional is left out");
        assert!(v.get("controlHolder").is_none());
    }

    #[test]
    fn nan_and_timestamps_follow_the_mapping() {
        let json = Json::new();
        let batch = pb::TelemetryBatch {
            device_time_s: vec![0.5],
            measured_um: vec![f64::NAN],
            ..Default::default()
        };
        let v = json.value(&batch);
        assert_eq!(v["measuredUm"][0], "NaN");
        let job = pb::Job {
            id: "job-1".into(),
            created_at: Some(prost_types::Timestamp {
                seconds: 0,
                nanos: 0,
            }),
            ..Default::default()
        };
        assert_eq!(json.value(&job)["createdAt"], "1970-01-01T00:00:00Z");
    }
}
