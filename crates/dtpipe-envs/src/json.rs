//! `env_args` text as robomimic writes it. Key order survives because the workspace builds
//! serde_json with `preserve_order`.

use serde::Serialize;

/// robomimic's text form of `env_args`: `json.dumps(env_meta, indent=4)`.
pub fn robomimic_json(value: &serde_json::Value) -> String {
    let mut out = Vec::new();
    let formatter = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut out, formatter);
    value
        .serialize(&mut ser)
        .expect("serialising a JSON value cannot fail");
    String::from_utf8(out).expect("serde_json writes UTF-8")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_key_order_and_numbers() {
        let text = r#"{"z": 1, "a": [0.05, -0.5, null, true], "m": {"y": "s", "b": 150}}"#;
        let v: serde_json::Value = serde_json::from_str(text).unwrap();
        assert_eq!(
            serde_json::to_string(&v).unwrap(),
            r#"{"z":1,"a":[0.05,-0.5,null,true],"m":{"y":"s","b":150}}"#
        );
        assert!(robomimic_json(&v).starts_with("{\n    \"z\": 1,\n    \"a\": [\n"));
    }
}
