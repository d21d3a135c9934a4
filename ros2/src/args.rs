//! `--ros-args`: the ROS 2 command line a launch file gives a node. `-r from:=to`
//! remaps a topic (and `__node:=`, `__ns:=` rename the node and move its namespace),
//! `-p name:=value` sets one of the node's parameters. Anything else is refused, naming
//! it: a node that silently ignored `--params-file` would run with settings its user
//! did not choose.

use std::collections::BTreeMap;

/// What `--ros-args` said.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RosArgs {
    /// `-r __node:=name`.
    pub node_name: Option<String>,
    /// `-r __ns:=/namespace`.
    pub namespace: Option<String>,
    /// `-r from:=to`, in the order given (the first rule that matches applies).
    pub remaps: Vec<(String, String)>,
    /// `-p name:=value`, the value as written (the node parses it).
    pub parameters: BTreeMap<String, String>,
}

impl RosArgs {
    /// Parses the arguments after `--ros-args` (up to an optional `--`).
    pub fn parse(args: &[String]) -> Result<RosArgs, String> {
        let mut out = RosArgs::default();
        let mut it = args.iter();
        while let Some(flag) = it.next() {
            match flag.as_str() {
                "--" => break,
                // A second `--ros-args` (launch files repeat it) starts a new block.
                "--ros-args" => {}
                "-r" | "--remap" | "-p" | "--param" => {
                    let rule = it
                        .next()
                        .ok_or_else(|| format!("--ros-args: `{flag}` needs a `name:=value`"))?;
                    let (from, to) = rule.split_once(":=").ok_or_else(|| {
                        format!("--ros-args: `{flag} {rule}` is not of the form `name:=value`")
                    })?;
                    if from.is_empty() || to.is_empty() {
                        return Err(format!("--ros-args: `{flag} {rule}` has an empty side"));
                    }
                    if matches!(flag.as_str(), "-p" | "--param") {
                        out.parameters.insert(from.to_string(), to.to_string());
                    } else {
                        out.remap(from, to)?;
                    }
                }
                other => {
                    return Err(format!(
                        "--ros-args: `{other}` is not supported (cbfd takes `-r from:=to`, \
                         `-r __node:=name`, `-r __ns:=/namespace` and `-p name:=value`)"
                    ))
                }
            }
        }
        Ok(out)
    }

    fn remap(&mut self, from: &str, to: &str) -> Result<(), String> {
        // `node_name:__node:=x` applies a rule to one node of a process; cbfd's
        // processes have one node, so the prefix is dropped.
        let from = from.rsplit_once(':').map_or(from, |(_, f)| f);
        match from {
            "__node" | "__name" => {
                crate::settings::check_base_name(to)
                    .map_err(|m| format!("--ros-args: `__node:={to}`: {m}"))?;
                self.node_name = Some(to.to_string());
            }
            "__ns" => {
                crate::settings::check_namespace(to)
                    .map_err(|m| format!("--ros-args: `__ns:={to}`: {m}"))?;
                self.namespace = Some(to.to_string());
            }
            _ => self.remaps.push((from.to_string(), to.to_string())),
        }
        Ok(())
    }

    /// Takes parameter `name`, parsed by `parse`; errors name the parameter.
    pub fn take<T>(
        &mut self,
        name: &str,
        parse: impl FnOnce(&str) -> Result<T, String>,
    ) -> Result<Option<T>, String> {
        match self.parameters.remove(name) {
            None => Ok(None),
            Some(v) => parse(&v)
                .map(Some)
                .map_err(|m| format!("--ros-args: parameter `{name}:={v}`: {m}")),
        }
    }

    /// Refuses the parameters no one took.
    pub fn finish(&self, known: &[&str]) -> Result<(), String> {
        match self.parameters.keys().next() {
            None => Ok(()),
            Some(k) => Err(format!(
                "--ros-args: this node has no parameter `{k}` (it has {})",
                known.join(", ")
            )),
        }
    }
}

/// A parameter in seconds: finite and positive.
pub fn seconds(v: &str) -> Result<f64, String> {
    match v.parse::<f64>() {
        Ok(s) if s.is_finite() && s > 0.0 => Ok(s),
        _ => Err("must be a positive number of seconds".into()),
    }
}

/// The full name of topic `name` for a node in `namespace`: a relative name is under
/// the namespace, `~/x` under the node's name, an absolute one stays.
pub fn resolve(namespace: &str, node: &str, name: &str) -> String {
    let ns = namespace.trim_end_matches('/');
    if let Some(rest) = name.strip_prefix("~/") {
        format!("{ns}/{node}/{rest}")
    } else if name.starts_with('/') {
        name.to_string()
    } else {
        format!("{ns}/{name}")
    }
}

/// The topic `name` after the remapping rules, fully qualified: a rule matches when its
/// `from` and the name resolve to the same full name (ROS 2's rule), and its `to` is
/// resolved in the same namespace.
pub fn remapped(rules: &[(String, String)], namespace: &str, node: &str, name: &str) -> String {
    let full = resolve(namespace, node, name);
    rules
        .iter()
        .find(|(from, _)| resolve(namespace, node, from) == full)
        .map_or(full, |(_, to)| resolve(namespace, node, to))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(s: &str) -> Vec<String> {
        s.split_whitespace().map(String::from).collect()
    }

    #[test]
    fn the_ros_command_line_is_read_as_ros_2_reads_it() {
        let a = RosArgs::parse(&args(
            "-r cmd_vel:=/robot/cmd_vel -p state_timeout:=0.2 -r __node:=safety --ros-args -r safety:__ns:=/r1 --remap odom:=odometry/filtered --param policy:=qp --",
        ))
        .unwrap();
        assert_eq!(a.node_name.as_deref(), Some("safety"));
        assert_eq!(a.namespace.as_deref(), Some("/r1"));
        assert_eq!(
            a.remaps,
            vec![
                ("cmd_vel".into(), "/robot/cmd_vel".into()),
                ("odom".into(), "odometry/filtered".into())
            ]
        );
        assert_eq!(a.parameters["state_timeout"], "0.2");
        assert_eq!(a.parameters["policy"], "qp");
        let ns = a.namespace.as_deref().unwrap();
        assert_eq!(
            remapped(&a.remaps, ns, "safety", "cmd_vel"),
            "/robot/cmd_vel"
        );
        assert_eq!(
            remapped(&a.remaps, ns, "safety", "odom"),
            "/r1/odometry/filtered"
        );
        assert_eq!(
            remapped(&a.remaps, ns, "safety", "/diagnostics"),
            "/diagnostics"
        );
        assert_eq!(
            remapped(&a.remaps, ns, "safety", "~/status"),
            "/r1/safety/status"
        );
        // A rule written with the full name matches the relative one too.
        let rules = vec![("/r1/odom".to_string(), "/odom".to_string())];
        assert_eq!(remapped(&rules, "/r1", "n", "odom"), "/odom");
        assert_eq!(remapped(&rules, "/", "n", "odom"), "/odom");
    }

    #[test]
    fn what_cbfd_does_not_take_is_refused_naming_it() {
        for (line, says) in [
            ("--params-file p.yaml", "--params-file"),
            ("-r", "needs"),
            ("-p timeout", "name:=value"),
            ("-p :=1", "empty"),
            ("-r __node:=9lives", "__node"),
            ("-r __ns:=relative", "__ns"),
            ("--log-level debug", "--log-level"),
        ] {
            let e = RosArgs::parse(&args(line)).unwrap_err();
            assert!(e.contains(says), "{line}: {e}");
        }
        let mut a = RosArgs::parse(&args("-p state_timeout:=-1 -p colour:=red")).unwrap();
        let e = a.take("state_timeout", seconds).unwrap_err();
        assert!(e.contains("state_timeout:=-1"), "{e}");
        let e = a.finish(&["state_timeout"]).unwrap_err();
        assert!(e.contains("`colour`"), "{e}");
    }
}
