//! `[ros2]`: how the scenario meets ROS 2 (`cbfd ros2 controller` and `plant`): the
//! namespace, the QoS of the state and the control, and an optional mapping of the
//! control onto `geometry_msgs/msg/Twist`. The scenario file keeps the table as it
//! is written (`cbfd_core` holds no ROS); its meaning and its errors are here.

use cbfd_core::expr::{Names, Program, Smoothness};
use cbfd_core::scenario::ExpressionNames;
use cbfd_core::{Error, Result, Scenario};
use serde::Deserialize;
use std::collections::BTreeMap;

/// The file's `[ros2]` table.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct Ros2Spec {
    namespace: Option<String>,
    reliability: Option<Reliability>,
    depth: Option<usize>,
    stamped_twist: Option<bool>,
    twist: Option<BTreeMap<String, String>>,
    state_message: Option<StateMessage>,
    nominal_message: Option<NominalMessage>,
    state_timeout: Option<f64>,
    nominal_timeout: Option<f64>,
    state: Option<BTreeMap<String, String>>,
    nominal: Option<BTreeMap<String, String>>,
    stop: Option<BTreeMap<String, f64>>,
}

/// What `cbfd ros2 filter` reads the robot's state from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateMessage {
    /// `nav_msgs/msg/Odometry`, mapped by `[ros2.state]` (the default).
    Odometry,
    /// `std_msgs/msg/Float64MultiArray`, the state in the scenario's order.
    Array,
}

/// What `cbfd ros2 filter` reads the nominal command from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NominalMessage {
    /// `geometry_msgs/msg/Twist` (what teleop_twist_keyboard and nav2 publish).
    Twist,
    /// `geometry_msgs/msg/TwistStamped`.
    TwistStamped,
}

/// The DDS reliability of the state and the control.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reliability {
    /// A lost sample is not sent again: the next state replaces it (the default).
    BestEffort,
    /// Lost samples are repaired, at the cost of waiting for them.
    Reliable,
}

/// The six fields of a `geometry_msgs/msg/Twist`, in the message's order.
pub const TWIST_FIELDS: [&str; 6] = [
    "linear_x",
    "linear_y",
    "linear_z",
    "angular_x",
    "angular_y",
    "angular_z",
];

/// `[ros2.twist]`: each field of the Twist an expression of the states and the
/// inputs (in that order in [`TwistMap::eval`]'s slice); a field not named is 0.
#[derive(Clone, Debug, PartialEq)]
pub struct TwistMap {
    fields: Vec<(usize, Program)>,
}

impl TwistMap {
    /// The Twist's six fields at state `x` and control `u`.
    pub fn eval(&self, x: &[f64], u: &[f64]) -> [f64; 6] {
        let vars: Vec<f64> = x.iter().chain(u).copied().collect();
        let mut out = [0.0; 6];
        for (k, p) in &self.fields {
            out[*k] = p.eval(&vars);
        }
        out
    }
}

/// The fields of a `nav_msgs/msg/Odometry` that `[ros2.state]` may use, in the order
/// [`StateMap::eval`] takes them: the pose, `yaw` (the heading of its quaternion), and
/// the twist.
pub const ODOMETRY_FIELDS: [&str; 14] = [
    "position_x",
    "position_y",
    "position_z",
    "orientation_x",
    "orientation_y",
    "orientation_z",
    "orientation_w",
    "yaw",
    "linear_x",
    "linear_y",
    "linear_z",
    "angular_x",
    "angular_y",
    "angular_z",
];

/// `[ros2.state]`: each state an expression of the odometry's fields.
#[derive(Clone, Debug, PartialEq)]
pub struct StateMap {
    states: Vec<Program>,
}

impl StateMap {
    /// The state from the [`ODOMETRY_FIELDS`] values.
    pub fn eval(&self, fields: &[f64; 14], x: &mut [f64]) {
        for (xi, p) in x.iter_mut().zip(&self.states) {
            *xi = p.eval(fields);
        }
    }
}

/// `[ros2.nominal]`: each input an expression of the states and the nominal Twist's
/// six fields (the inverse of `[ros2.twist]`).
#[derive(Clone, Debug, PartialEq)]
pub struct NominalMap {
    inputs: Vec<Program>,
}

impl NominalMap {
    /// `u_ref` at state `x` for the Twist `fields`.
    pub fn eval(&self, x: &[f64], fields: &[f64; 6], u_ref: &mut [f64]) {
        let vars: Vec<f64> = x.iter().chain(fields).copied().collect();
        for (u, p) in u_ref.iter_mut().zip(&self.inputs) {
            *u = p.eval(&vars);
        }
    }
}

/// What `[ros2]` says, with its defaults.
#[derive(Clone, Debug, PartialEq)]
pub struct Ros2Settings {
    /// The topics' namespace (`/cbfd`): `<namespace>/state`, `/control`, ...
    pub namespace: String,
    pub reliability: Reliability,
    /// Keep last `depth` samples of the state and the control (1).
    pub depth: usize,
    /// Also publish the control as a Twist on `<namespace>/cmd_vel`.
    pub twist: Option<TwistMap>,
    /// `cmd_vel` as `geometry_msgs/msg/TwistStamped` (what Jazzy's diff_drive_controller
    /// reads), its header stamped with the state's stamp; else a plain `Twist`.
    pub stamped_twist: bool,
    /// The filter's state message.
    pub state_message: StateMessage,
    /// The filter's nominal command message.
    pub nominal_message: NominalMessage,
    /// With no state for this long [s], the filter sends the stop command (0.5).
    pub state_timeout: f64,
    /// A nominal command older than this [s] is stale: the filter sends the stop
    /// command instead (0.5, twist_mux's default).
    pub nominal_timeout: f64,
    /// `[ros2.state]`, needed to read an `Odometry`.
    pub state: Option<StateMap>,
    /// `[ros2.nominal]`, needed by the filter.
    pub nominal: Option<NominalMap>,
    /// `[ros2.stop]`: the Twist the filter sends when it cannot filter (zero).
    pub stop: [f64; 6],
}

impl Default for Ros2Settings {
    fn default() -> Self {
        Ros2Settings {
            namespace: "/cbfd".into(),
            reliability: Reliability::BestEffort,
            depth: 1,
            twist: None,
            stamped_twist: false,
            state_message: StateMessage::Odometry,
            nominal_message: NominalMessage::Twist,
            state_timeout: 0.5,
            nominal_timeout: 0.5,
            state: None,
            nominal: None,
            stop: [0.0; 6],
        }
    }
}

impl Ros2Settings {
    /// Sets the namespace after [`check_namespace`], without a trailing `/` (but `/`).
    pub fn set_namespace(&mut self, ns: &str) -> std::result::Result<(), String> {
        check_namespace(ns)?;
        let trimmed = ns.trim_end_matches('/');
        self.namespace = if trimmed.is_empty() { "/" } else { trimmed }.to_string();
        Ok(())
    }

    /// The settings `--ros-args -p` may set, as a ROS node's parameters.
    pub const PARAMETERS: [&'static str; 5] = [
        "namespace",
        "reliability",
        "depth",
        "state_timeout",
        "nominal_timeout",
    ];

    /// Applies and takes the `-p` parameters among [`Ros2Settings::PARAMETERS`];
    /// errors name the parameter.
    pub fn take_parameters(
        &mut self,
        a: &mut crate::args::RosArgs,
    ) -> std::result::Result<(), String> {
        if let Some(ns) = a.take("namespace", |v| Ok(v.to_string()))? {
            self.set_namespace(&ns)
                .map_err(|m| format!("--ros-args: parameter `namespace:={ns}`: {m}"))?;
        }
        if let Some(r) = a.take("reliability", |v| match v {
            "best_effort" => Ok(Reliability::BestEffort),
            "reliable" => Ok(Reliability::Reliable),
            _ => Err("must be best_effort or reliable".into()),
        })? {
            self.reliability = r;
        }
        if let Some(d) = a.take("depth", |v| match v.parse::<usize>() {
            Ok(d) if (1..=1000).contains(&d) => Ok(d),
            _ => Err("must be 1 to 1000".into()),
        })? {
            self.depth = d;
        }
        if let Some(t) = a.take("state_timeout", crate::args::seconds)? {
            self.state_timeout = t;
        }
        if let Some(t) = a.take("nominal_timeout", crate::args::seconds)? {
            self.nominal_timeout = t;
        }
        Ok(())
    }

    /// The scenario's `[ros2]` table (the defaults without one); errors name the key.
    pub fn of(sc: &Scenario) -> Result<Ros2Settings> {
        let Some(table) = &sc.run.ros2 else {
            return Ok(Ros2Settings::default());
        };
        let spec: Ros2Spec = serde_path_to_error::deserialize(toml::Value::Table(table.clone()))
            .map_err(|e| {
                let path = e.path().to_string();
                let key = if path == "." {
                    "ros2".to_string()
                } else {
                    format!("ros2.{path}")
                };
                Error::invalid(&key, e.into_inner().to_string())
            })?;
        Ros2Settings::from_spec(&spec, &sc.run.names)
    }

    /// Checks `spec`; the states and inputs of `names` are what a Twist field may
    /// use, its params the named constants. Errors name the key.
    fn from_spec(spec: &Ros2Spec, names: &ExpressionNames) -> Result<Ros2Settings> {
        let (states, inputs, params) = (&names.states, &names.inputs, &names.params);
        let mut s = Ros2Settings::default();
        if let Some(ns) = &spec.namespace {
            s.set_namespace(ns)
                .map_err(|m| Error::invalid("ros2.namespace", m))?;
        }
        if let Some(r) = spec.reliability {
            s.reliability = r;
        }
        if let Some(d) = spec.depth {
            if !(1..=1000).contains(&d) {
                return Err(Error::invalid("ros2.depth", "must be 1 to 1000"));
            }
            s.depth = d;
        }
        if let Some(stamped) = spec.stamped_twist {
            if spec.twist.is_none() {
                return Err(Error::invalid(
                    "ros2.stamped_twist",
                    "needs a [ros2.twist] mapping",
                ));
            }
            s.stamped_twist = stamped;
        }
        if let Some(map) = &spec.twist {
            let variables: Vec<String> = states.iter().chain(inputs).cloned().collect();
            let names = Names {
                variables: &variables,
                constants: Some(params),
                forbidden: &[],
            };
            let mut fields = Vec::new();
            for (field, text) in map {
                let key = format!("ros2.twist.{field}");
                let k = TWIST_FIELDS
                    .iter()
                    .position(|f| f == field)
                    .ok_or_else(|| {
                        Error::invalid(
                            &key,
                            format!("is not a Twist field (one of {})", TWIST_FIELDS.join(", ")),
                        )
                    })?;
                let p = Program::compile(text, &names, Smoothness::Any)
                    .map_err(|e| Error::invalid(&key, e.to_string()))?;
                fields.push((k, p));
            }
            if fields.is_empty() {
                return Err(Error::invalid("ros2.twist", "names no field"));
            }
            s.twist = Some(TwistMap { fields });
        }
        if let Some(m) = spec.state_message {
            s.state_message = m;
        }
        if let Some(m) = spec.nominal_message {
            s.nominal_message = m;
        }
        for (key, given, to) in [
            (
                "ros2.state_timeout",
                spec.state_timeout,
                &mut s.state_timeout,
            ),
            (
                "ros2.nominal_timeout",
                spec.nominal_timeout,
                &mut s.nominal_timeout,
            ),
        ] {
            if let Some(t) = given {
                *to = crate::args::seconds(&t.to_string()).map_err(|m| Error::invalid(key, m))?;
            }
        }
        let odometry: Vec<String> = ODOMETRY_FIELDS.iter().map(|f| f.to_string()).collect();
        if let Some(map) = &spec.state {
            let programs = each_named(map, "ros2.state", states, &odometry, params)?;
            s.state = Some(StateMap { states: programs });
        }
        if let Some(map) = &spec.nominal {
            let variables: Vec<String> = states
                .iter()
                .cloned()
                .chain(TWIST_FIELDS.iter().map(|f| f.to_string()))
                .collect();
            let programs = each_named(map, "ros2.nominal", inputs, &variables, params)?;
            s.nominal = Some(NominalMap { inputs: programs });
        }
        if let Some(stop) = &spec.stop {
            for (field, v) in stop {
                let key = format!("ros2.stop.{field}");
                let k = TWIST_FIELDS
                    .iter()
                    .position(|f| f == field)
                    .ok_or_else(|| Error::invalid(&key, "is not a Twist field"))?;
                if !v.is_finite() {
                    return Err(Error::invalid(&key, "must be finite"));
                }
                s.stop[k] = *v;
            }
        }
        Ok(s)
    }
}

/// One program per name of `targets` (each must be given, nothing else may be), over
/// `variables`; errors name the key.
fn each_named(
    map: &BTreeMap<String, String>,
    table: &str,
    targets: &[String],
    variables: &[String],
    params: &BTreeMap<String, f64>,
) -> Result<Vec<Program>> {
    let names = Names {
        variables,
        constants: Some(params),
        forbidden: &[],
    };
    if let Some(extra) = map.keys().find(|k| !targets.contains(k)) {
        return Err(Error::invalid(
            format!("{table}.{extra}"),
            format!("is not one of {}", targets.join(", ")),
        ));
    }
    targets
        .iter()
        .map(|t| {
            let key = format!("{table}.{t}");
            let text = map
                .get(t)
                .ok_or_else(|| Error::invalid(&key, "is missing (each one needs an expression)"))?;
            Program::compile(text, &names, Smoothness::Any)
                .map_err(|e| Error::invalid(&key, e.to_string()))
        })
        .collect()
}

/// A node's base name: a letter or `_`, then letters, digits or `_`.
pub fn check_base_name(name: &str) -> std::result::Result<(), String> {
    let ok = name
        .chars()
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "\"{name}\" is not a name (a letter or _, then letters, digits or _)"
        ))
    }
}

/// A ROS 2 namespace: absolute, its tokens letters, digits and `_`, none starting
/// with a digit, no empty token.
pub fn check_namespace(ns: &str) -> std::result::Result<(), String> {
    let Some(rest) = ns.strip_prefix('/') else {
        return Err(format!("\"{ns}\" must start with /"));
    };
    let rest = rest.strip_suffix('/').unwrap_or(rest);
    if rest.is_empty() {
        return Ok(());
    }
    for token in rest.split('/') {
        let ok = token
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
            && token.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !ok {
            return Err(format!(
                "\"{ns}\": \"{token}\" is not a name (a letter or _, then letters, digits or _)"
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn namespaces_follow_the_ros_rules() {
        for ok in ["/", "/cbfd", "/robot_1/cbfd", "/cbfd/"] {
            assert!(check_namespace(ok).is_ok(), "{ok}");
        }
        for bad in ["cbfd", "/1robot", "/a//b", "/a-b", ""] {
            assert!(check_namespace(bad).is_err(), "{bad}");
        }
    }
}

#[cfg(test)]
mod scenario_tests {
    use super::Ros2Settings;
    use cbfd_core::Scenario;

    /// The water vehicle's file with its `[ros2]` tables replaced by `ros2`, and its
    /// settings.
    fn load(ros2: &str) -> cbfd_core::Result<Ros2Settings> {
        let text = include_str!("../../config/water_vehicle.toml");
        let base = &text[..text.find("[ros2]").expect("the file has [ros2]")];
        Ros2Settings::of(&Scenario::from_toml(&format!("{base}\n{ros2}"))?)
    }

    #[test]
    fn the_ros2_table_is_read_with_its_defaults() {
        let s = load("").unwrap();
        assert_eq!(s, super::Ros2Settings::default());
        let s = load("[ros2]\nnamespace = \"/robot_1/\"\nreliability = \"reliable\"\ndepth = 5\n[ros2.twist]\nangular_z = \"2 * u + x3\"\n")
            .unwrap();
        assert_eq!(s.namespace, "/robot_1");
        assert_eq!(s.reliability, super::Reliability::Reliable);
        assert_eq!(s.depth, 5);
        assert_eq!(
            s.twist.unwrap().eval(&[0.0, 0.0, 0.5], &[1.0]),
            [0.0, 0.0, 0.0, 0.0, 0.0, 2.5]
        );
    }

    #[test]
    fn odometry_and_a_nominal_twist_map_to_the_state_and_u_ref() {
        let s = load("[ros2]\nstate_timeout = 0.2\n[ros2.state]\nx1 = \"position_x\"\nx2 = \"position_y + 1\"\nx3 = \"yaw\"\n[ros2.nominal]\nu = \"2 * angular_z - x3\"\n[ros2.stop]\nlinear_x = -0.1\n")
            .unwrap();
        assert_eq!(s.state_timeout, 0.2);
        assert_eq!(s.stop, [-0.1, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let mut odom = crate::msgs::Odometry::default();
        odom.pose.pose.position.x = 3.0;
        odom.pose.pose.position.y = 4.0;
        // A quarter turn about z, not normalized: yaw pi/2 all the same.
        odom.pose.pose.orientation = crate::msgs::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 2.0,
            w: 2.0,
        };
        let mut x = [0.0; 3];
        s.state.unwrap().eval(&odom.fields(), &mut x);
        assert_eq!(x, [3.0, 5.0, std::f64::consts::FRAC_PI_2]);
        let mut u = [0.0];
        s.nominal
            .unwrap()
            .eval(&x, &[1.0, 0.0, 0.0, 0.0, 0.0, 1.5], &mut u);
        assert_eq!(u, [3.0 - std::f64::consts::FRAC_PI_2]);
    }

    #[test]
    fn a_bad_ros2_table_is_refused_naming_the_key() {
        for (table, key) in [
            ("[ros2]\nnamespace = \"cbfd\"\n", "ros2.namespace"),
            ("[ros2]\ndepth = 0\n", "ros2.depth"),
            ("[ros2]\ndepth = \"seven\"\n", "ros2.depth"),
            ("[ros2]\nnamespace = 3\n", "ros2.namespace"),
            ("[ros2]\nstamped_twist = \"yes\"\n", "ros2.stamped_twist"),
            ("[ros2.twist]\nangular_z = 2\n", "ros2.twist.angular_z"),
            ("[ros2]\nstamped_twist = true\n", "ros2.stamped_twist"),
            ("[ros2]\nreliability = \"sometimes\"\n", "ros2.reliability"),
            ("[ros2]\nqos = 1\n", "qos"),
            ("[ros2.twist]\nlinear_w = \"u\"\n", "ros2.twist.linear_w"),
            (
                "[ros2.state]\nx1 = \"position_x\"\nx3 = \"yaw\"\n",
                "ros2.state.x2",
            ),
            (
                "[ros2.state]\nx1 = \"a\"\nx2 = \"b\"\nx3 = \"c\"\nx9 = \"yaw\"\n",
                "ros2.state.x9",
            ),
            (
                "[ros2.state]\nx1 = \"position_x\"\nx2 = \"position_y\"\nx3 = \"heading\"\n",
                "ros2.state.x3",
            ),
            ("[ros2.nominal]\nu = \"yaw\"\n", "ros2.nominal.u"),
            ("[ros2.stop]\nlinear_w = 1.0\n", "ros2.stop.linear_w"),
            ("[ros2]\nstate_timeout = -1.0\n", "ros2.state_timeout"),
            ("[ros2]\nnominal_timeout = 0\n", "ros2.nominal_timeout"),
            ("[ros2]\nstate_message = \"pose\"\n", "ros2.state_message"),
            (
                "[ros2.twist]\nangular_z = \"u + y\"\n",
                "ros2.twist.angular_z",
            ),
        ] {
            let e = load(table)
                .err()
                .unwrap_or_else(|| panic!("{table} was accepted"));
            assert!(e.to_string().contains(key), "{table}: {e}");
        }
    }
}
