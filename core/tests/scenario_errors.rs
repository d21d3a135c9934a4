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
fn every_shipped_scenario_in_config_loads() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
    let mut loaded = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let text = std::fs::read_to_string(&path).unwrap();
            if let Err(e) = Scenario::from_toml(&text) {
                panic!("{}: {e}", path.display());
            }
            loaded += 1;
        }
    }
    assert!(loaded >= 8, "{loaded} scenario files in {}", dir.display());
}

#[test]
fn each_bad_field_is_named() {
    let cases: Vec<(String, &str)> = vec![
        (replaced("dt = 0.01", "dt = 0.01\nspeeed = 3"), "speeed"),
        (
            replaced("speed = 1.0", "speed = 1.0\nmass = 3.0"),
            "system.mass",
        ),
        (
            replaced("radius_sq = 0.7", "radius_sq = 0.7\nradius = 0.8"),
            "barrier[0].radius",
        ),
        (replaced("radius_sq = 0.7\n", ""), "barrier[0].radius_sq"),
        (
            replaced("class_k = [2.0, 2.0]", "class_k = [2.0, \"two\"]"),
            "barrier[0].class_k[1]",
        ),
        (
            replaced("kind = \"circle\"", "kind = \"ellipse\""),
            "barrier[0].kind",
        ),
        (
            replaced("kind = \"heading\"", "kind = \"heading\"\nkp = 2.0"),
            "reference.kp",
        ),
        (
            replaced("seed = 11", "seed = 11\ndisturbance = \"gusty\""),
            "dagger.disturbance",
        ),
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
            replaced("label_margin = 0.6", "label_margin = -1.0"),
            "dagger.label_margin",
        ),
        (
            replaced("activation = \"relu\"", "activation = \"gelu\""),
            "nn.activation",
        ),
        (
            replaced(
                "activation = \"relu\"",
                "activation = \"relu\"\nlayer_share = 1.5",
            ),
            "nn.layer_share",
        ),
        (
            replaced(
                "activation = \"relu\"",
                "activation = \"relu\"\nlayer_share = nan",
            ),
            "nn.layer_share",
        ),
        (
            replaced("p = 0.5", "p = 0.5\nselect = \"certified\""),
            "dagger.select",
        ),
        (
            replaced("p = 0.5", "p = 0.5\nlayer_samples = 100"),
            "dagger.layer_samples",
        ),
    ];
    for (text, key) in cases {
        let e = err_of(&text);
        assert!(
            e.contains(&format!("`{key}`")),
            "error does not name `{key}`: {e}"
        );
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

/// Every leaf of a parsed scenario, with its full path (`barrier[0].class_k[1]`),
/// which an error about it must name.
fn leaves(v: &toml::Value, path: String, out: &mut Vec<String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                leaves(v, p, out);
            }
        }
        toml::Value::Array(a) if a.iter().all(|e| e.is_table()) && !a.is_empty() => {
            for (i, e) in a.iter().enumerate() {
                leaves(e, format!("{path}[{i}]"), out);
            }
        }
        toml::Value::Array(a) => {
            out.push(path.clone());
            for (i, e) in a.iter().enumerate() {
                if !e.is_array() {
                    out.push(format!("{path}[{i}]"));
                }
            }
        }
        _ => out.push(path),
    }
}

/// The value at `path` (as [`leaves`] spells it).
fn at<'a>(root: &'a mut toml::Value, path: &str) -> &'a mut toml::Value {
    let mut cur = root;
    for part in path.split('.') {
        let (name, index) = match part.split_once('[') {
            Some((n, rest)) => (
                n,
                Some(rest.trim_end_matches(']').parse::<usize>().unwrap()),
            ),
            None => (part, None),
        };
        cur = cur.get_mut(name).unwrap();
        if let Some(i) = index {
            cur = cur.get_mut(i).unwrap();
        }
    }
    cur
}

/// Sets each leaf in turn to what `bad` makes of it (None: skip), and checks that
/// the scenario is refused by an error naming the leaf's full path. Returns how many.
fn sweep(text: &str, bad: impl Fn(&str, &toml::Value) -> Option<toml::Value>) -> usize {
    let root: toml::Value = toml::from_str(text).unwrap();
    let mut all = Vec::new();
    leaves(&root, String::new(), &mut all);
    let mut tried = 0;
    for path in all {
        // `[ros2]` is the ROS crate's to read, and its tests sweep it.
        if path.starts_with("ros2") {
            continue;
        }
        let mut v = root.clone();
        let Some(new) = bad(&path, at(&mut v, &path)) else {
            continue;
        };
        *at(&mut v, &path) = new.clone();
        match Scenario::from_toml(&toml::to_string(&v).unwrap()) {
            Ok(_) => panic!("accepted `{path} = {new}`"),
            Err(e) => {
                let e = e.to_string();
                assert!(
                    e.contains(&format!("`{path}`")),
                    "`{path} = {new}`: the error does not name `{path}`: {e}"
                );
            }
        }
        tried += 1;
    }
    tried
}

#[test]
fn every_field_of_the_wrong_type_is_named() {
    for text in [WATER, include_str!("../../config/double_integrator.toml")] {
        let tried = sweep(text, |_, cur| {
            Some(match cur {
                toml::Value::String(_) => toml::Value::Integer(7),
                _ => toml::Value::String("seven".into()),
            })
        });
        assert!(tried > 30, "only {tried} fields");
    }
}

#[test]
fn every_number_that_is_not_finite_is_named() {
    for text in [WATER, include_str!("../../config/double_integrator.toml")] {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let tried = sweep(text, |_, cur| {
                // Integers (counts, seeds, indices) cannot hold NaN in TOML; their
                // wrong type is the other sweep's.
                match cur {
                    toml::Value::Float(_) => Some(toml::Value::Float(bad)),
                    _ => None,
                }
            });
            assert!(tried >= 10, "only {tried} fields");
        }
    }
}

#[test]
fn every_count_that_must_be_positive_is_named() {
    for key in [
        "dagger.iterations",
        "dagger.initial_states",
        "dagger.validation_states",
        "dagger.subsample",
        "dagger.counterexamples",
        "nn.epochs",
        "nn.batch_size",
        "nn.samples_per_epoch",
    ] {
        let mut v: toml::Value = toml::from_str(WATER).unwrap();
        let (table, field) = key.split_once('.').unwrap();
        v[table]
            .as_table_mut()
            .unwrap()
            .insert(field.into(), toml::Value::Integer(0));
        let e = Scenario::from_toml(&toml::to_string(&v).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("`{key}`")), "`{key} = 0`: {e}");
        v[table]
            .as_table_mut()
            .unwrap()
            .insert(field.into(), toml::Value::Integer(-3));
        let e = Scenario::from_toml(&toml::to_string(&v).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("`{key}`")), "`{key} = -3`: {e}");
    }
}

#[test]
fn a_bad_rate_bound_names_its_key() {
    let text = include_str!("../../config/water_vehicle.toml");
    for (line, key) in [
        ("rate_bound = [0.1, 0.2]", "disturbance.rate_bound"),
        ("rate_bound = [-0.1]", "disturbance.rate_bound[0]"),
    ] {
        let bad = text.replacen("[disturbance]", &format!("[disturbance]\n{line}"), 1);
        let err = Scenario::from_toml(&bad).unwrap_err().to_string();
        assert!(err.contains(key), "{line}: {err}");
    }
}

#[test]
fn the_certify_region_is_read_and_a_bad_one_names_its_key() {
    // The shipped file's own `[certify]` (three lines) out, so that each case adds one.
    let lines: Vec<&str> = WATER.lines().collect();
    let at = lines
        .iter()
        .position(|l| l.starts_with("[certify]"))
        .expect("shipped");
    let base = [&lines[..at], &lines[at + 3..]].concat().join("\n");
    let shipped = Scenario::from_toml(WATER).unwrap();
    // The shipped region is the workspace: it holds X0 and every obstacle.
    let region = shipped.run.certify_region.expect("the shipped region");
    let x0 = &shipped.model.initial;
    assert!(
        (0..3).all(|i| region.lower()[i] <= x0.lower()[i] && x0.upper()[i] <= region.upper()[i])
    );
    assert_eq!(region.lower()[..2], [0.0, 0.0]);
    assert!(Scenario::from_toml(&base)
        .unwrap()
        .run
        .certify_region
        .is_none());
    let good = format!("{base}\n[certify]\nlower = [8.0, 5.0, -3.0]\nupper = [9.0, 11.0, 3.0]\n");
    let sc = Scenario::from_toml(&good).unwrap();
    let region = sc.run.certify_region.expect("read");
    assert_eq!(
        (region.lower()[..3].to_vec(), region.upper()[..3].to_vec()),
        (vec![8.0, 5.0, -3.0], vec![9.0, 11.0, 3.0])
    );
    // A run setting: the model (and its hash, which the weights carry) is unchanged.
    assert_eq!(
        sc.model.hash,
        Scenario::from_toml(WATER).unwrap().model.hash
    );
    for (section, key) in [
        ("lower = [8.0, 5.0]\nupper = [9.0, 11.0]", "certify"),
        (
            "lower = [8.0, 5.0, 4.0]\nupper = [9.0, 11.0, 3.0]",
            "certify.lower[2]",
        ),
        (
            "lower = [8.0, 5.0, -3.0]\nupper = [9.0, 11.0, nan]",
            "certify.upper",
        ),
        (
            "lower = [8.0, 5.0, -3.0]\nupper = [9.0, 11.0, 3.0]\nside = 1",
            "certify.side",
        ),
    ] {
        let err = err_of(&format!("{base}\n[certify]\n{section}\n"));
        assert!(err.contains(&format!("`{key}")), "{section}: {err}");
    }
}
