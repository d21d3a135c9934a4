//! Bad scenarios are refused with a message that names the key.

use cbfd_core::Scenario;

const WATER: &str = include_str!("../../config/water_vehicle.toml");

fn err_of(text: &str) -> String {
    match Scenario::from_toml(text) {
        Ok(_) => panic!("accepted a bad scenario"),
        Err(e) => e.to_string(),
    }
}

fn replaced(from: &str, to: &str) -> String {
    assert!(WATER.contains(from), "fixture drifted: {from}");
    WATER.replacen(from, to, 1)
}

#[test]
fn shipped_scenarios_load() {
    Scenario::from_toml(WATER).unwrap();
    Scenario::from_toml(include_str!("../../config/double_integrator.toml")).unwrap();
}

#[test]
fn each_bad_field_is_named() {
    let cases: Vec<(String, &str)> = vec![
        (replaced("dt = 0.01", "dt = 0.01\nspeeed = 3"), "speeed"),
        (replaced("dt = 0.01", "dt = \"fast\""), "dt"),
        (replaced("dt = 0.01", "dt = nan"), "dt"),
        (replaced("dt = 0.01", "dt = -0.01"), "dt"),
        (replaced("speed = 1.0", "speed = inf"), "system.speed"),
        (
            replaced("kind = \"unicycle\"", "kind = \"boat\""),
            "system.kind",
        ),
        (
            replaced(
                "lower = [-0.1]\nupper = [0.1]",
                "lower = [0.2]\nupper = [0.1]",
            ),
            "disturbance.lower[0]",
        ),
        (
            replaced("matrix = [[1.0], [1.0], [0.0]]", "matrix = [[1.0], [1.0]]"),
            "disturbance.matrix",
        ),
        (
            replaced("radius_sq = 0.7", "radius_sq = -0.7"),
            "barrier[0].radius_sq",
        ),
        (
            replaced("center = [4.0, 2.5]", "center = [4.0]"),
            "barrier[0].center",
        ),
        (
            replaced(
                "states = [0, 1]\ncenter = [4.0, 2.5]",
                "states = [0, 7]\ncenter = [4.0, 2.5]",
            ),
            "barrier[0].states[1]",
        ),
        (
            replaced(
                "relative_degree = 2\nclass_k = [2.0, 2.0]",
                "relative_degree = 3\nclass_k = [2.0, 2.0, 2.0]",
            ),
            "barrier[0].relative_degree",
        ),
        (
            replaced("class_k = [2.0, 2.0]", "class_k = [2.0, -1.0]"),
            "barrier[0].class_k[1]",
        ),
        (
            replaced("center = [4.0, 2.5]", "center = [8.5, 7.0]"),
            "initial",
        ),
        (
            replaced("center = [1.0, 1.0]", "center = [4.0, 2.5]"),
            "goal.center",
        ),
        (
            replaced(
                "lower = [8.0, 5.0, -3.141592653589793]",
                "lower = [10.0, 5.0, -3.141592653589793]",
            ),
            "initial.lower[0]",
        ),
        (
            replaced(
                "upper = [9.0, 11.0, 3.141592653589793]",
                "upper = [9.0, 11.0]",
            ),
            "initial",
        ),
        (replaced("gain = 1.0", "gain = 0.0"), "reference.gain"),
        (replaced("p = 0.5", "p = 1.5"), "dagger.p"),
        (
            replaced("label_margin = 0.4", "label_margin = -1.0"),
            "dagger.label_margin",
        ),
        (
            replaced("activation = \"relu\"", "activation = \"gelu\""),
            "nn.activation",
        ),
    ];
    for (text, key) in cases {
        let e = err_of(&text);
        assert!(e.contains(key), "error does not name `{key}`: {e}");
    }
}

#[test]
fn a_wrong_relative_degree_is_refused() {
    // h = x1^2 - 1 on the unicycle's state has relative degree 2, not 1:
    // with relative_degree = 1 the input never appears.
    let text = replaced(
        "relative_degree = 2\nclass_k = [2.0, 2.0]",
        "relative_degree = 1\nclass_k = [2.0]",
    );
    let e = err_of(&text);
    assert!(
        e.contains("obstacle_1") && e.contains("relative degree"),
        "{e}"
    );
    // A barrier on the heading alone has relative degree 1, not 2.
    let di = include_str!("../../config/double_integrator.toml").replace(
        "states = [0]\ncenter = [0.0]",
        "states = [1]\ncenter = [5.0]",
    );
    let e = err_of(&di);
    assert!(
        e.contains("relative_degree = 2") && e.contains("Lg h"),
        "{e}"
    );
}
