//! What a goniometer version leaned on (`Calibration.own_prior`), for
//! `calibrations show` and `calibrate --wait`: text and JSON; the same line
//! for `local fit --lean-on`.

use serde_json::{Value, json};
use trunkcal::pb;
use trunkcal::pb::calibration_spec::LeanOn;
use trunkcal_engine::calibration::OwnPriorUse;

/// `CalibrationSpec.lean_on` as asked: a calibration name, "none", or null
/// (the default).
pub(crate) fn lean_on_json(s: &pb::CalibrationSpec) -> Value {
    match &s.lean_on {
        Some(LeanOn::LeanOnCalibration(name)) => Value::String(name.clone()),
        Some(LeanOn::LeanOnNothing(true)) => Value::String("none".into()),
        Some(LeanOn::LeanOnNothing(false)) | None => Value::Null,
    }
}

pub(crate) fn own_prior_json(u: Option<&pb::OwnPriorUse>) -> Value {
    let Some(u) = u else {
        return Value::Null;
    };
    json!({
        "calibration": u.calibration,
        "version": u.version,
        "reason": u.reason,
        "sensors": u.sensors.iter().map(|s| json!({
            "name": s.name,
            "leaned": s.leaned,
            "rotation_change_deg": s.rotation_change_deg,
        })).collect::<Vec<_>>(),
    })
}

/// One line: `leaned on v3 (newest motion-capture version): chest 0.4°,
/// abdomen 1.1°; fitted alone: left moved 10.2°`, or why it leaned on
/// nothing.
pub(crate) fn own_prior_line(u: &pb::OwnPriorUse) -> String {
    if u.version == 0 {
        return format!(
            "leaned on nothing ({}): the paper's weighted average (eq. 8)",
            u.reason
        );
    }
    let sensors = u.sensors.iter();
    let sensors: Vec<SensorLean<'_>> = sensors
        .map(|s| (s.name.as_str(), s.rotation_change_deg, s.leaned))
        .collect();
    leaned_line(&format!("v{}", u.version), Some(&u.reason), &sensors)
}

/// The same line for `local fit --lean-on FILE` (the engine's record, no
/// version: the file is named instead).
pub(crate) fn local_own_prior_line(file: &str, u: &OwnPriorUse) -> String {
    let sensors = u.sensors.iter();
    let sensors: Vec<SensorLean<'_>> = sensors
        .map(|s| (s.name.as_str(), s.rotation_change_deg, s.leaned))
        .collect();
    leaned_line(file, None, &sensors)
}

/// One sensor of a lean, whichever side (server or `local fit`) made it:
/// its name, rotation change (degrees; `None`: not in the earlier
/// calibration) and whether it leaned.
type SensorLean<'a> = (&'a str, Option<f64>, bool);

/// `leaned on SOURCE (REASON): chest 0.4°; fitted alone: left moved 10.2°,
/// right not in SOURCE` — the server's version or `local fit`'s file.
fn leaned_line(source: &str, reason: Option<&str>, sensors: &[SensorLean<'_>]) -> String {
    let change = |&(name, change, _): &SensorLean<'_>| match change {
        Some(d) => format!("{name} {d:.1}°"),
        None => format!("{name} not in {source}"),
    };
    let leaned: Vec<String> = sensors.iter().filter(|s| s.2).map(change).collect();
    let alone: Vec<String> = sensors
        .iter()
        .filter(|s| !s.2)
        .map(|s| match s.1 {
            Some(d) => format!("{} moved {d:.1}°", s.0),
            None => change(s),
        })
        .collect();
    let mut line = format!("leaned on {source}");
    if let Some(reason) = reason {
        line += &format!(" ({reason})");
    }
    if !leaned.is_empty() {
        line += &format!(": {}", leaned.join(", "));
    }
    if !alone.is_empty() {
        line += &format!("; fitted alone: {}", alone.join(", "));
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sensor(name: &str, change: Option<f64>, leaned: bool) -> pb::OwnPriorSensor {
        pb::OwnPriorSensor {
            name: name.into(),
            leaned,
            rotation_change_deg: change,
        }
    }

    #[test]
    fn the_line_names_the_version_and_each_sensor() {
        let u = pb::OwnPriorUse {
            calibration: "recipients/r/calibrations/3".into(),
            version: 3,
            reason: "newest motion-capture version".into(),
            sensors: vec![
                sensor("chest", Some(0.42), true),
                sensor("left", Some(10.23), false),
                sensor("right", None, false),
            ],
        };
        assert_eq!(
            own_prior_line(&u),
            "leaned on v3 (newest motion-capture version): chest 0.4°; \
             fitted alone: left moved 10.2°, right not in v3"
        );
        let none = pb::OwnPriorUse {
            reason: "opted out".into(),
            ..Default::default()
        };
        assert_eq!(
            own_prior_line(&none),
            "leaned on nothing (opted out): the paper's weighted average (eq. 8)"
        );
        assert_eq!(
            own_prior_json(Some(&u))["sensors"][2]["rotation_change_deg"],
            Value::Null
        );
    }
}
