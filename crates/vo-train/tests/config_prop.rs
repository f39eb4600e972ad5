//! Property tests of `config.json` (issue 21): the JSON text broken the ways of
//! `support/mutations.rs`, and valid JSON with any field set to a hostile value, never panic or
//! hang, and every error names the file.

#[path = "../../vo-geometry/tests/support/mutations.rs"]
mod mutations;

use std::path::Path;
use std::time::Instant;

use proptest::prelude::*;
use serde_json::{json, Value};
use vo_train::TrainConfig;

const PATH: &str = "fake/run/config.json";

fn tiny_json() -> String {
    TrainConfig::preset("tiny").unwrap().to_json()
}

/// Every leaf of `v` as a JSON pointer.
fn leaves(v: &Value, at: String, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => m
            .iter()
            .for_each(|(k, x)| leaves(x, format!("{at}/{k}"), out)),
        Value::Array(a) => a
            .iter()
            .enumerate()
            .for_each(|(i, x)| leaves(x, format!("{at}/{i}"), out)),
        _ => out.push(at),
    }
}

fn hostile_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(json!(null)),
        Just(json!(0)),
        Just(json!(-1)),
        Just(json!(1e308)),
        Just(json!(-1e308)),
        Just(json!(1e-320)),
        Just(json!(u64::MAX)),
        Just(json!(i64::MIN)),
        Just(json!(0.5)),
        Just(json!(true)),
        Just(json!("")),
        Just(json!("paper")),
        Just(json!("none")),
        Just(json!([])),
        Just(json!({})),
        Just(json!({ "kind": "list" })),
        any::<i64>().prop_map(|n| json!(n)),
        any::<f64>()
            .prop_filter("JSON numbers are finite", |x| x.is_finite())
            .prop_map(|x| json!(x)),
        "[a-z]{0,8}".prop_map(|s| json!(s)),
    ]
}

fn check(text: &str) -> Result<(), TestCaseError> {
    let t0 = Instant::now();
    let r = TrainConfig::parse_json_at(text, Path::new(PATH), "tiny");
    if let Ok(c) = &r {
        prop_assert!(c.validate().is_ok());
    }
    mutations::check(r, PATH, t0)
}

proptest! {
    #![proptest_config(mutations::config(1000))]

    #[test]
    fn config_text(bytes in mutations::hostile(tiny_json().into_bytes())) {
        check(&String::from_utf8_lossy(&bytes))?;
    }

    #[test]
    fn config_field_values(picks in proptest::collection::vec((any::<prop::sample::Index>(), hostile_value()), 1..4)) {
        let mut v: Value = serde_json::from_str(&tiny_json()).unwrap();
        for (ix, new) in picks {
            let mut all = Vec::new();
            leaves(&v, String::new(), &mut all);
            if all.is_empty() {
                break;
            }
            let at = ix.get(&all).clone();
            if let Some(slot) = v.pointer_mut(&at) {
                *slot = new;
            }
        }
        check(&v.to_string())?;
    }
}

#[test]
fn errors_name_the_file_and_a_bom_is_accepted() {
    let p = Path::new(PATH);
    let e = TrainConfig::parse_json_at("{\"preset\": \"nope\"}", p, "tiny")
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("config file fake/run/config.json: unknown preset 'nope'"),
        "{e}"
    );
    let e = TrainConfig::parse_json_at("[1]", p, "tiny")
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "config file fake/run/config.json: expected a JSON object at the top level"
    );
    let bom = format!("\u{feff}{}", tiny_json());
    assert_eq!(
        TrainConfig::parse_json_at(&bom, p, "tiny").unwrap(),
        TrainConfig::preset("tiny").unwrap()
    );
}
