//! The ROS 2 messages cbfd speaks, laid out as their `.msg` files: serde writes the
//! fields in declaration order, which is the CDR order every ROS 2 middleware reads.

use ros2_client::MessageTypeName;
use serde::{Deserialize, Serialize};

/// A message with its ROS 2 type (`package/msg/Name`).
pub trait RosMessage: std::fmt::Debug + Serialize + for<'de> Deserialize<'de> + 'static {
    const PACKAGE: &'static str;
    const NAME: &'static str;

    fn type_name() -> MessageTypeName {
        MessageTypeName::new(Self::PACKAGE, Self::NAME)
    }
}

macro_rules! ros_message {
    ($t:ty, $package:literal, $name:literal) => {
        impl RosMessage for $t {
            const PACKAGE: &'static str = $package;
            const NAME: &'static str = $name;
        }
    };
}

/// `std_msgs/msg/MultiArrayDimension`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MultiArrayDimension {
    pub label: String,
    pub size: u32,
    pub stride: u32,
}

/// `std_msgs/msg/MultiArrayLayout`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MultiArrayLayout {
    pub dim: Vec<MultiArrayDimension>,
    pub data_offset: u32,
}

/// `std_msgs/msg/Float64MultiArray`: the state and the control.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Float64MultiArray {
    pub layout: MultiArrayLayout,
    pub data: Vec<f64>,
}
ros_message!(Float64MultiArray, "std_msgs", "Float64MultiArray");

impl Float64MultiArray {
    /// A vector: one dimension named `label`.
    pub fn vector(label: String, data: Vec<f64>) -> Self {
        let size = data.len() as u32;
        Float64MultiArray {
            layout: MultiArrayLayout {
                dim: vec![MultiArrayDimension {
                    label,
                    size,
                    stride: size,
                }],
                data_offset: 0,
            },
            data,
        }
    }

    /// The stamp a control carries in its dimension's label ([`Stamp::label`]).
    pub fn stamp(&self) -> Option<Stamp> {
        self.layout
            .dim
            .first()
            .and_then(|d| Stamp::from_label(&d.label))
    }
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Twist`: the control mapped by `[ros2.twist]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}
ros_message!(Twist, "geometry_msgs", "Twist");

impl Twist {
    /// From the six fields in the message's order.
    pub fn from_fields(f: [f64; 6]) -> Twist {
        Twist {
            linear: Vector3 {
                x: f[0],
                y: f[1],
                z: f[2],
            },
            angular: Vector3 {
                x: f[3],
                y: f[4],
                z: f[5],
            },
        }
    }
}

impl Twist {
    /// The six fields in the message's order ([`Twist::from_fields`] inverted).
    pub fn fields(&self) -> [f64; 6] {
        let (l, a) = (self.linear, self.angular);
        [l.x, l.y, l.z, a.x, a.y, a.z]
    }
}

/// `geometry_msgs/msg/Point`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    /// The identity, as the `.msg` file's default `w = 1`.
    fn default() -> Self {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

impl Quaternion {
    /// The rotation about z of the quaternion (yaw, ZYX convention, as tf2's
    /// `getRPY`), in [-pi, pi]. Both arguments of `atan2` scale with `|q|^2`, so a
    /// quaternion need not be normalized.
    pub fn yaw(&self) -> f64 {
        let Quaternion { x, y, z, w } = *self;
        (2.0 * (w * z + x * y)).atan2(w * w + x * x - y * y - z * z)
    }
}

/// `geometry_msgs/msg/Pose`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// A 6x6 covariance, row-major: `float64[36]`, a fixed array (CDR writes no length),
/// which serde's derive does not take beyond 32 entries.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Covariance(pub [f64; 36]);

impl Default for Covariance {
    fn default() -> Self {
        Covariance([0.0; 36])
    }
}

impl Serialize for Covariance {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = Covariance;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 float64")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut a: A,
            ) -> Result<Covariance, A::Error> {
                let mut c = [0.0; 36];
                for (i, v) in c.iter_mut().enumerate() {
                    *v = a
                        .next_element()?
                        .ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                Ok(Covariance(c))
            }
        }
        d.deserialize_tuple(36, Visit)
    }
}

/// `geometry_msgs/msg/PoseWithCovariance`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance,
}

/// `geometry_msgs/msg/TwistWithCovariance`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance,
}

/// `nav_msgs/msg/Odometry`: the robot's state, as a mobile base publishes it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}
ros_message!(Odometry, "nav_msgs", "Odometry");

impl Odometry {
    /// The values of [`crate::settings::ODOMETRY_FIELDS`], in that order.
    pub fn fields(&self) -> [f64; 14] {
        let (p, q) = (self.pose.pose.position, self.pose.pose.orientation);
        let t = self.twist.twist.fields();
        [
            p.x,
            p.y,
            p.z,
            q.x,
            q.y,
            q.z,
            q.w,
            q.yaw(),
            t[0],
            t[1],
            t[2],
            t[3],
            t[4],
            t[5],
        ]
    }
}

/// `geometry_msgs/msg/TwistStamped`: the Twist with the state's stamp.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}
ros_message!(TwistStamped, "geometry_msgs", "TwistStamped");

/// `builtin_interfaces/msg/Time`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

/// `std_msgs/msg/Header`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `diagnostic_msgs/msg/KeyValue`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// `diagnostic_msgs/msg/DiagnosticStatus`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// [`DiagnosticStatus::OK`], `WARN` or `ERROR` (ROS's `byte`).
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

impl DiagnosticStatus {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;

    /// The value of `key`, if present.
    pub fn value(&self, key: &str) -> Option<&str> {
        self.values
            .iter()
            .find(|kv| kv.key == key)
            .map(|kv| kv.value.as_str())
    }
}

/// `diagnostic_msgs/msg/DiagnosticArray`: one per state the controller received.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}
ros_message!(DiagnosticArray, "diagnostic_msgs", "DiagnosticArray");

/// A state's stamp: nanoseconds since the Unix epoch, the DDS source timestamp the
/// state was written with (every ROS 2 publisher sets it). Replies carry it back.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Stamp(pub i64);

impl Stamp {
    const PREFIX: &'static str = "stamp=";

    /// Now on the system clock (what DDS source timestamps use).
    pub fn now() -> Stamp {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Stamp(t.as_nanos() as i64)
    }

    pub fn time(self) -> Time {
        Time {
            sec: self.0.div_euclid(1_000_000_000) as i32,
            nanosec: self.0.rem_euclid(1_000_000_000) as u32,
        }
    }

    /// `stamp=<sec>.<nanosec, 9 digits>`: the control's dimension label, readable in
    /// `ros2 topic echo`, since `Float64MultiArray` has no header.
    pub fn label(self) -> String {
        let t = self.time();
        format!("{}{}.{:09}", Self::PREFIX, t.sec, t.nanosec)
    }

    pub fn from_label(label: &str) -> Option<Stamp> {
        let (sec, nanosec) = label.strip_prefix(Self::PREFIX)?.split_once('.')?;
        if nanosec.len() != 9 {
            return None;
        }
        let sec: i64 = sec.parse().ok()?;
        let nanosec: i64 = nanosec.parse().ok()?;
        Some(Stamp(sec.checked_mul(1_000_000_000)?.checked_add(nanosec)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stamp_survives_its_label() {
        for ns in [0, 1, 999_999_999, 1_797_512_003_326_288_030, -1] {
            let s = Stamp(ns);
            assert_eq!(Stamp::from_label(&s.label()), Some(s), "{}", s.label());
        }
        assert_eq!(Stamp::from_label("stamp=1.5"), None);
        assert_eq!(Stamp::from_label("u"), None);
    }
}
