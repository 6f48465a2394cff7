//! The longest text every free-text field of the API may hold, checked in
//! the api layer before anything is read or written, so a refused request
//! leaves nothing behind.
//!
//! Why these numbers: stored text must never make a response pass the
//! message limit (16 MiB by default), whatever the callers stored. A page
//! holds at most 1000 items (`store::MAX_PAGE_SIZE`), so per item:
//!
//! | response item | largest stored text | × page | total |
//! |---|---|---|---|
//! | `Recipient` | code + display name 2 × 200, notes 4096, 16 sensors × (64 name + 200 site) = 8 720 B, with names and times < 9 KB | 1000 | < 9 MB |
//! | `Session` | notes 4096, 16 sensor names × 64 = 5 120 B, < 6 KB in all | 1000 | < 6 MB |
//! | `AuditEvent` | actor 241 (`token:{id} ({given})`), target < 200, detail ≤ 2000 (a resolution) or 200 + 20 (a label), < 2.5 KB | 1000 | < 2.5 MB |
//! | `Token` | label 200, names < 100, < 400 B | 1000 | < 0.4 MB |
//! | `Clinic` | display name 200, < 300 B | 1000 | < 0.3 MB |
//! | `RecalibrationRequest` | reason + resolution 2 × 2000, actors 2 × 241, < 5 KB | 1000 | < 5 MB |
//! | `Calibration` | document ≤ 128 KB (59 KB measured for 16 sensors, the most), spec < 3 KB (trials 2 × 256, 32 sensor names), the newest 20 activations × (actor 241 + reason 2000 + time 12) B = 45 KB, < 180 KB | 50 (`MAX_CALIBRATION_PAGE_SIZE`) | < 9 MB |
//! | `CalibrationHistoryEntry` | spec-derived names < 3 KB, the newest 20 active periods × (241 + 2000 + 24) B = 45 KB, < 50 KB | 50 | < 2.5 MB |
//!
//! Names and single-line fields also refuse control characters (a newline
//! in an actor would forge a line in a text export of the audit trail).

use super::error::{ApiError, invalid};

/// A kind of free-text field: its longest value in bytes (UTF-8), and
/// whether it may span lines.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct TextLimit {
    pub(crate) max_bytes: usize,
    pub(crate) multi_line: bool,
}

const fn line(max_bytes: usize) -> TextLimit {
    TextLimit {
        max_bytes,
        multi_line: false,
    }
}

const fn block(max_bytes: usize) -> TextLimit {
    TextLimit {
        max_bytes,
        multi_line: true,
    }
}

/// Display names, external codes, sensor sites, token labels, clinic names.
pub(crate) const NAME: TextLimit = line(200);
/// The person named in an audited action (`ActivateCalibration.actor`).
pub(crate) const ACTOR: TextLimit = line(200);
/// A sensor's name (also `[A-Za-z0-9-]+`, checked by the engine's rule).
pub(crate) const SENSOR_NAME: TextLimit = line(64);
/// Notes on a recipient or a session.
pub(crate) const NOTES: TextLimit = block(4096);
/// Why a recalibration is requested, and how it was resolved.
pub(crate) const REASON: TextLimit = block(2000);
/// A trial selection (`0-4,7`).
pub(crate) const TRIALS: TextLimit = line(256);
/// A resource name in a request (`recipients/{id}/…`); ids are at most 128.
pub(crate) const RESOURCE_NAME: TextLimit = line(512);
/// A page token as this server issues them (about 60 bytes).
pub(crate) const PAGE_TOKEN: TextLimit = line(256);

impl TextLimit {
    /// `INVALID_ARGUMENT` naming `field` and the limit unless `value` fits.
    pub(crate) fn check(self, field: &str, value: &str) -> Result<(), ApiError> {
        if value.len() > self.max_bytes {
            return Err(invalid(
                field,
                format!(
                    "at most {} bytes, got {}; nothing was stored",
                    self.max_bytes,
                    value.len()
                ),
            ));
        }
        let bad = value
            .chars()
            .position(|c| c.is_control() && !(self.multi_line && matches!(c, '\n' | '\r' | '\t')));
        if let Some(at) = bad {
            let what = if self.multi_line {
                "control characters other than newline and tab"
            } else {
                "control characters (newlines, tabs, …): it is a single line"
            };
            return Err(invalid(
                field,
                format!("must not contain {what} (character {at})"),
            ));
        }
        Ok(())
    }

    /// [`Self::check`] of each item of a repeated field, as `field[i]`,
    /// after checking there are at most `max_items`.
    pub(crate) fn check_each<S: AsRef<str>>(
        self,
        field: &str,
        values: &[S],
        max_items: usize,
    ) -> Result<(), ApiError> {
        if values.len() > max_items {
            return Err(invalid(
                field,
                format!("at most {max_items} items, got {}", values.len()),
            ));
        }
        for (i, v) in values.iter().enumerate() {
            self.check(&format!("{field}[{i}]"), v.as_ref())?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refusal(r: Result<(), ApiError>) -> String {
        match r {
            Err(ApiError::InvalidArgument { field, message }) => format!("{field}: {message}"),
            other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
        }
    }

    #[test]
    fn a_value_at_the_limit_passes_and_one_byte_more_is_refused_naming_field_and_limit() {
        NAME.check("recipient.display_name", &"a".repeat(200))
            .unwrap();
        let m = refusal(NAME.check("recipient.display_name", &"a".repeat(201)));
        assert_eq!(
            m,
            "recipient.display_name: at most 200 bytes, got 201; nothing was stored"
        );
        // Bytes, not characters: 100 two-byte characters fill a name.
        NAME.check("x", &"é".repeat(100)).unwrap();
        assert!(NAME.check("x", &"é".repeat(101)).is_err());
        NOTES.check("notes", &"n".repeat(4096)).unwrap();
        assert!(NOTES.check("notes", &"n".repeat(4097)).is_err());
    }

    #[test]
    fn single_lines_refuse_newlines_and_notes_keep_them() {
        let m = refusal(ACTOR.check("actor", "Dr A\n2026-12-17 admin activated"));
        assert!(
            m.starts_with("actor: must not contain control characters"),
            "{m}"
        );
        assert!(ACTOR.check("actor", "Dr A\u{7}").is_err());
        assert!(ACTOR.check("actor", "Dr Ä. Nüñez").is_ok());
        NOTES
            .check("notes", "line one\nline two\tand a tab\r\n")
            .unwrap();
        assert!(NOTES.check("notes", "bell \u{7}").is_err());
        assert!(NOTES.check("notes", "nul \0").is_err());
    }

    #[test]
    fn repeated_fields_are_bounded_in_count_and_each_item() {
        let many: Vec<String> = (0..100_000).map(|i| format!("s{i}")).collect();
        let m = refusal(SENSOR_NAME.check_each("exclude_sensors", &many, 16));
        assert_eq!(m, "exclude_sensors: at most 16 items, got 100000");
        let one_long = vec!["s1".to_string(), "x".repeat(65)];
        let m = refusal(SENSOR_NAME.check_each("sensors", &one_long, 16));
        assert!(m.starts_with("sensors[1]: at most 64 bytes"), "{m}");
    }

    /// Every string field a request message can carry (walked from the
    /// API's own descriptors, nested messages included), with what bounds
    /// it. A new string field fails this test until it is given a limit.
    #[test]
    fn every_string_a_request_carries_is_bounded() {
        use prost::Message;
        use prost_types::field_descriptor_proto::{Label, Type};
        use prost_types::{DescriptorProto, FileDescriptorSet};
        use std::collections::{BTreeMap, BTreeSet};

        // (path, what bounds it). `[]`: a repeated field, also bounded
        // in count (sensors to 16, or to the recipient's count).
        let audited: &[(&str, &str)] = &[
            ("ActivateCalibrationRequest.actor", "ACTOR"),
            ("ActivateCalibrationRequest.reason", "REASON"),
            (
                "ActivateCalibrationRequest.request_id",
                "MAX_REQUEST_ID_LEN (idempotency), never echoed",
            ),
            (
                "CreateRecipientRequest.request_id",
                "MAX_REQUEST_ID_LEN (idempotency), never echoed",
            ),
            (
                "RefitMovedSensorsRequest.request_id",
                "MAX_REQUEST_ID_LEN (idempotency), never echoed",
            ),
            (
                "RequestRecalibrationRequest.request_id",
                "MAX_REQUEST_ID_LEN (idempotency), never echoed",
            ),
            (
                "ResolveRecalibrationRequestRequest.request_id",
                "MAX_REQUEST_ID_LEN (idempotency), never echoed",
            ),
            (
                "ReweightCalibrationRequest.request_id",
                "MAX_REQUEST_ID_LEN (idempotency), never echoed",
            ),
            (
                "StartCalibrationRequest.request_id",
                "MAX_REQUEST_ID_LEN (idempotency), never echoed",
            ),
            (
                "UploadSessionRequest.header.request_id",
                "MAX_REQUEST_ID_LEN (idempotency), never echoed",
            ),
            ("ActivateCalibrationRequest.name", "RESOURCE_NAME"),
            ("CancelJobRequest.name", "RESOURCE_NAME"),
            ("CompareCalibrationsRequest.a", "RESOURCE_NAME"),
            ("CompareCalibrationsRequest.b", "RESOURCE_NAME"),
            ("CreateClinicRequest.clinic.display_name", "NAME"),
            ("CreateClinicRequest.clinic.name", "ignored: output only"),
            ("CreateRecipientRequest.recipient.clinic", "RESOURCE_NAME"),
            ("CreateRecipientRequest.recipient.display_name", "NAME"),
            ("CreateRecipientRequest.recipient.external_code", "NAME"),
            (
                "CreateRecipientRequest.recipient.name",
                "ignored: output only",
            ),
            ("CreateRecipientRequest.recipient.notes", "NOTES"),
            (
                "CreateRecipientRequest.recipient.sensors[].name",
                "SENSOR_NAME, 16 at most",
            ),
            ("CreateRecipientRequest.recipient.sensors[].site", "NAME"),
            ("CreateTokenRequest.clinic", "RESOURCE_NAME"),
            ("CreateTokenRequest.label", "NAME"),
            ("CreateTokenRequest.recipient", "RESOURCE_NAME"),
            ("DeleteRecipientRequest.name", "RESOURCE_NAME"),
            ("EvaluateCalibrationRequest.name", "RESOURCE_NAME"),
            ("EvaluateCalibrationRequest.session", "RESOURCE_NAME"),
            ("EvaluateCalibrationRequest.trials", "TRIALS"),
            ("FuseRequest.open.recipient", "RESOURCE_NAME"),
            ("GetCalibrationRequest.name", "RESOURCE_NAME"),
            ("GetDriftReportRequest.recipient", "RESOURCE_NAME"),
            ("GetJobRequest.name", "RESOURCE_NAME"),
            ("GetRecalibrationAdviceRequest.recipient", "RESOURCE_NAME"),
            ("GetRecipientRequest.name", "RESOURCE_NAME"),
            ("GetSessionRequest.name", "RESOURCE_NAME"),
            ("ListAuditEventsRequest.page_token", "PAGE_TOKEN"),
            ("ListCalibrationHistoryRequest.page_token", "PAGE_TOKEN"),
            ("ListCalibrationHistoryRequest.parent", "RESOURCE_NAME"),
            ("ListCalibrationsRequest.page_token", "PAGE_TOKEN"),
            ("ListCalibrationsRequest.parent", "RESOURCE_NAME"),
            ("ListClinicsRequest.page_token", "PAGE_TOKEN"),
            ("ListJobsRequest.page_token", "PAGE_TOKEN"),
            ("ListJobsRequest.parent", "RESOURCE_NAME"),
            ("ListRecalibrationRequestsRequest.page_token", "PAGE_TOKEN"),
            ("ListRecalibrationRequestsRequest.parent", "RESOURCE_NAME"),
            ("ListRecipientsRequest.page_token", "PAGE_TOKEN"),
            ("ListSessionsRequest.page_token", "PAGE_TOKEN"),
            ("ListSessionsRequest.parent", "RESOURCE_NAME"),
            ("ListTokensRequest.page_token", "PAGE_TOKEN"),
            ("ReadSessionFramesRequest.name", "RESOURCE_NAME"),
            ("RefitMovedSensorsRequest.base", "RESOURCE_NAME"),
            ("RefitMovedSensorsRequest.candidate", "RESOURCE_NAME"),
            (
                "RefitMovedSensorsRequest.sensors[]",
                "SENSOR_NAME, 16 at most",
            ),
            ("RequestRecalibrationRequest.reason", "REASON"),
            ("RequestRecalibrationRequest.recipient", "RESOURCE_NAME"),
            ("ResolveRecalibrationRequestRequest.name", "RESOURCE_NAME"),
            ("ResolveRecalibrationRequestRequest.resolution", "REASON"),
            ("ReviewCalibrationRequest.name", "RESOURCE_NAME"),
            ("RevokeTokenRequest.name", "RESOURCE_NAME"),
            (
                "ReweightCalibrationRequest.exclude_sensors[]",
                "SENSOR_NAME, the recipient's count at most, stored once each",
            ),
            ("ReweightCalibrationRequest.name", "RESOURCE_NAME"),
            ("StartCalibrationRequest.parent", "RESOURCE_NAME"),
            (
                "StartCalibrationRequest.spec.excluded_sensors[]",
                "ignored: output only",
            ),
            (
                "StartCalibrationRequest.spec.merged_sensors[]",
                "ignored: output only",
            ),
            (
                "StartCalibrationRequest.spec.lean_on_calibration",
                "RESOURCE_NAME",
            ),
            ("StartCalibrationRequest.spec.test_session", "RESOURCE_NAME"),
            ("StartCalibrationRequest.spec.test_trials", "TRIALS"),
            (
                "StartCalibrationRequest.spec.training_session",
                "RESOURCE_NAME",
            ),
            ("StartCalibrationRequest.spec.training_trials", "TRIALS"),
            (
                "UpdateRecipientRequest.recipient.clinic",
                "ignored: not in the update mask's paths",
            ),
            ("UpdateRecipientRequest.recipient.display_name", "NAME"),
            (
                "UpdateRecipientRequest.recipient.external_code",
                "ignored: not in the update mask's paths",
            ),
            ("UpdateRecipientRequest.recipient.name", "RESOURCE_NAME"),
            ("UpdateRecipientRequest.recipient.notes", "NOTES"),
            (
                "UpdateRecipientRequest.recipient.sensors[].name",
                "ignored: not in the update mask's paths",
            ),
            (
                "UpdateRecipientRequest.recipient.sensors[].site",
                "ignored: not in the update mask's paths",
            ),
            (
                "UpdateRecipientRequest.update_mask.paths[]",
                "compared with notes and display_name, never stored; echoed cut",
            ),
            (
                "UploadSessionRequest.chunk.frames[].label",
                "one of the posture labels, else refused; echoed cut",
            ),
            ("UploadSessionRequest.header.notes", "NOTES"),
            ("UploadSessionRequest.header.parent", "RESOURCE_NAME"),
            (
                "UploadSessionRequest.header.sensors[]",
                "SENSOR_NAME, 16 at most, must be the recipient's",
            ),
            ("WatchJobRequest.name", "RESOURCE_NAME"),
        ];
        let fds = FileDescriptorSet::decode(trunkcal_proto::FILE_DESCRIPTOR_SET).unwrap();
        let messages: BTreeMap<String, &DescriptorProto> = fds
            .file
            .iter()
            .flat_map(|f| {
                let package = f.package().to_string();
                f.message_type
                    .iter()
                    .map(move |m| (format!(".{package}.{}", m.name()), m))
            })
            .collect();
        fn walk(
            messages: &BTreeMap<String, &DescriptorProto>,
            type_name: &str,
            path: &str,
            depth: usize,
            out: &mut BTreeSet<String>,
        ) {
            let Some(m) = messages.get(type_name) else {
                return; // google.protobuf.* (timestamps, masks): no free text
            };
            for f in &m.field {
                let repeated = if f.label() == Label::Repeated {
                    "[]"
                } else {
                    ""
                };
                let p = format!("{path}.{}{repeated}", f.name());
                match f.r#type() {
                    Type::String => {
                        out.insert(p);
                    }
                    Type::Message if depth < 4 => walk(messages, f.type_name(), &p, depth + 1, out),
                    _ => {}
                }
            }
        }
        let mut found = BTreeSet::new();
        for file in &fds.file {
            for service in &file.service {
                for method in &service.method {
                    let input = method.input_type();
                    let short = input.rsplit('.').next().unwrap();
                    walk(&messages, input, short, 0, &mut found);
                }
            }
        }
        let listed: BTreeSet<String> = audited.iter().map(|(p, _)| p.to_string()).collect();
        assert!(audited.iter().all(|(_, bound)| !bound.is_empty()));
        let missing: Vec<_> = found.difference(&listed).collect();
        let stale: Vec<_> = listed.difference(&found).collect();
        assert!(
            missing.is_empty() && stale.is_empty(),
            "request strings without a listed limit: {missing:#?}\nlisted but gone: {stale:#?}"
        );
    }

    /// The arithmetic in the module comment, for the largest listings.
    #[test]
    fn a_full_page_of_the_largest_items_stays_far_below_the_message_limit() {
        let limit = 16 * 1024 * 1024;
        let recipient = 2 * NAME.max_bytes + NOTES.max_bytes + 16 * (64 + NAME.max_bytes) + 300;
        assert!(recipient * 1000 < limit * 6 / 10, "{recipient}");
        let session = NOTES.max_bytes + 16 * SENSOR_NAME.max_bytes + 300;
        assert!(session * 1000 < limit / 2, "{session}");
        let request = 2 * REASON.max_bytes + 2 * (ACTOR.max_bytes + 41) + 300;
        assert!(request * 1000 < limit / 2, "{request}");
        // Each activation shown carries its reason (`Activation.reason`).
        let shown = crate::store::MAX_ACTIVATIONS_SHOWN as usize;
        let activations = shown * (ACTOR.max_bytes + 41 + REASON.max_bytes + 12);
        let calibration = 128 * 1024 + 3 * 1024 + activations + 1024;
        let page = crate::store::MAX_CALIBRATION_PAGE_SIZE as usize;
        assert!(calibration * page < limit * 6 / 10, "{calibration}");
    }
}
