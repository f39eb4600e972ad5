//! Tests of `vo report`: labels, and variants named against the real paper preset (reading,
//! grouping, tables, targets and errors are tested in vo_eval::summary).

use super::*;
use vo_eval::summary::differs_from_paper;

#[test]
fn variants_are_named_against_the_paper_setup() {
    let cfg =
        |name: &str| serde_json::to_value(vo_train::TrainConfig::preset(name).unwrap()).unwrap();
    let paper = cfg("paper");
    assert!(differs_from_paper(&paper, &paper).is_empty());
    let mut tiny = cfg("tiny");
    tiny["seed"] = 7.into();
    tiny["model"]["warp_padding"] = "border".into();
    let d = differs_from_paper(&tiny, &paper);
    for want in [
        "loss.scales=2",
        "model.pose.width_mult=0.5",
        "loader.height=32",
        "model.warp_padding=\"border\"",
        "model.depth.activation=\"elu\"",
        "loader.principal_point=\"pixel_centres\"",
    ] {
        assert!(d.iter().any(|x| x == want), "{want} missing from {d:?}");
    }
    // Bookkeeping is not a variant.
    assert!(
        !d.iter().any(|x| x.starts_with("seed")
            || x.starts_with("steps")
            || x.starts_with("validation")),
        "{d:?}"
    );
    // A config.json from before a field existed takes the paper's value for it.
    let mut old = cfg("paper");
    old["model"].as_object_mut().unwrap().remove("warp_padding");
    old["model"]["depth"]
        .as_object_mut()
        .unwrap()
        .remove("activation");
    old.as_object_mut().unwrap().remove("lr_schedule");
    assert!(differs_from_paper(&old, &paper).is_empty());
}
/// The fixture run of tests/fixtures, read through the CLI's labels and the real paper preset.
#[test]
fn labelled_inputs_read_against_the_paper_preset() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures");
    let inputs: Vec<String> = ["run_tiny_v0", "run_tiny_v0.eval_pose.json"]
        .iter()
        .map(|f| format!("b={}", fixtures.join(f).display()))
        .collect();
    let runs = collect(&inputs).unwrap();
    assert_eq!(runs.len(), 1);
    assert_eq!(runs[0].label, "b");
    let t = runs[0].train.as_ref().unwrap();
    assert!(
        t.differs_from_paper.iter().any(|x| x == "loader.height=32"),
        "{:?}",
        t.differs_from_paper
    );
    assert_eq!(runs[0].poses.len(), 1);
    let err = format!("{:#}", collect(&["nope/x.json".to_string()]).unwrap_err());
    assert!(err.contains("x.json: no such file"), "{err}");
}

#[test]
fn labels_split_only_on_a_plain_prefix() {
    assert_eq!(
        split_input("r=1=a/b.json"),
        ("r".into(), PathBuf::from("1=a/b.json"))
    );
    assert_eq!(
        split_input("a/b=c.json"),
        ("run".into(), PathBuf::from("a/b=c.json"))
    );
    assert_eq!(
        split_input("x.json"),
        ("run".into(), PathBuf::from("x.json"))
    );
}
