//! The Rust types of `navheads_msgs/action/NavigateWithInstruction` against the interface package
//! `ros/navheads_msgs/`: the goal, result and feedback have the `.action` file's fields in its
//! order with its types (read from the structs through serde, the path their CDR takes), the
//! result's `OUTCOME_*` constants are the outcomes the robot reports, and the package builds that
//! file under the name the robot's DDS type names use.
#![cfg(feature = "ros2")]

use std::path::PathBuf;

use navheads_controller::ros2::navigate::{self, Feedback, Goal, NavResult, Outcome};
use serde::Serialize;
use serde::ser::{self, Impossible, SerializeSeq, SerializeStruct};

fn package_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../ros/navheads_msgs")
}

/// One section of an `.action` file: its fields `(type, name)` and its constants `(type, name,
/// value)`, comments and blank lines dropped.
#[derive(Debug, Default)]
struct Section {
    fields: Vec<(String, String)>,
    constants: Vec<(String, String, String)>,
}

fn parse_action(text: &str) -> Vec<Section> {
    let mut sections = vec![Section::default()];
    for raw in text.lines() {
        let line = raw.trim();
        if line == "---" {
            sections.push(Section::default());
            continue;
        }
        // A `#` inside a quoted constant value is not a comment; none of ours has one.
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let (type_name, rest) = line.split_once(char::is_whitespace).expect(raw);
        let rest = rest.trim();
        let section = sections.last_mut().unwrap();
        match rest.split_once('=') {
            Some((name, value)) => section.constants.push((
                type_name.into(),
                name.trim().into(),
                value.trim().trim_matches('"').into(),
            )),
            None => {
                assert!(
                    !rest.contains(char::is_whitespace),
                    "default values are not used: {raw}"
                );
                section.fields.push((type_name.into(), rest.into()));
            }
        }
    }
    sections
}

/// A value's layout as a ROS interface file spells it: `uint32`, `string`, `uint16[]`, or a
/// struct's fields.
#[derive(Debug, Clone, PartialEq)]
enum Layout {
    Type(String),
    Fields(Vec<(String, String)>),
}

#[derive(Debug)]
struct Unsupported(String);

impl std::fmt::Display for Unsupported {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Unsupported {}

impl ser::Error for Unsupported {
    fn custom<T: std::fmt::Display>(msg: T) -> Self {
        Unsupported(msg.to_string())
    }
}

/// Records the layout of what serde serializes: scalars by their ROS names, sequences by their
/// first element, structs by their fields in order.
struct Recorder;

fn scalar(name: &str) -> Result<Layout, Unsupported> {
    Ok(Layout::Type(name.into()))
}

fn unsupported<T>(what: &str) -> Result<T, Unsupported> {
    Err(Unsupported(format!(
        "{what} has no ROS interface type here"
    )))
}

impl ser::Serializer for Recorder {
    type Ok = Layout;
    type Error = Unsupported;
    type SerializeSeq = SeqRecorder;
    type SerializeTuple = Impossible<Layout, Unsupported>;
    type SerializeTupleStruct = Impossible<Layout, Unsupported>;
    type SerializeTupleVariant = Impossible<Layout, Unsupported>;
    type SerializeMap = Impossible<Layout, Unsupported>;
    type SerializeStruct = StructRecorder;
    type SerializeStructVariant = Impossible<Layout, Unsupported>;

    fn serialize_bool(self, _: bool) -> Result<Layout, Unsupported> {
        scalar("bool")
    }
    fn serialize_i8(self, _: i8) -> Result<Layout, Unsupported> {
        scalar("int8")
    }
    fn serialize_i16(self, _: i16) -> Result<Layout, Unsupported> {
        scalar("int16")
    }
    fn serialize_i32(self, _: i32) -> Result<Layout, Unsupported> {
        scalar("int32")
    }
    fn serialize_i64(self, _: i64) -> Result<Layout, Unsupported> {
        scalar("int64")
    }
    fn serialize_u8(self, _: u8) -> Result<Layout, Unsupported> {
        scalar("uint8")
    }
    fn serialize_u16(self, _: u16) -> Result<Layout, Unsupported> {
        scalar("uint16")
    }
    fn serialize_u32(self, _: u32) -> Result<Layout, Unsupported> {
        scalar("uint32")
    }
    fn serialize_u64(self, _: u64) -> Result<Layout, Unsupported> {
        scalar("uint64")
    }
    fn serialize_f32(self, _: f32) -> Result<Layout, Unsupported> {
        scalar("float32")
    }
    fn serialize_f64(self, _: f64) -> Result<Layout, Unsupported> {
        scalar("float64")
    }
    fn serialize_char(self, _: char) -> Result<Layout, Unsupported> {
        unsupported("char")
    }
    fn serialize_str(self, _: &str) -> Result<Layout, Unsupported> {
        scalar("string")
    }
    fn serialize_bytes(self, _: &[u8]) -> Result<Layout, Unsupported> {
        scalar("uint8[]")
    }
    fn serialize_none(self) -> Result<Layout, Unsupported> {
        unsupported("an Option")
    }
    fn serialize_some<T: ?Sized + Serialize>(self, _: &T) -> Result<Layout, Unsupported> {
        unsupported("an Option")
    }
    fn serialize_unit(self) -> Result<Layout, Unsupported> {
        unsupported("()")
    }
    fn serialize_unit_struct(self, _: &'static str) -> Result<Layout, Unsupported> {
        unsupported("a unit struct")
    }
    fn serialize_unit_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
    ) -> Result<Layout, Unsupported> {
        unsupported("an enum")
    }
    fn serialize_newtype_struct<T: ?Sized + Serialize>(
        self,
        _: &'static str,
        value: &T,
    ) -> Result<Layout, Unsupported> {
        value.serialize(self)
    }
    fn serialize_newtype_variant<T: ?Sized + Serialize>(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: &T,
    ) -> Result<Layout, Unsupported> {
        unsupported("an enum")
    }
    fn serialize_seq(self, _: Option<usize>) -> Result<SeqRecorder, Unsupported> {
        Ok(SeqRecorder(None))
    }
    fn serialize_tuple(self, _: usize) -> Result<Self::SerializeTuple, Unsupported> {
        unsupported("a tuple")
    }
    fn serialize_tuple_struct(
        self,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleStruct, Unsupported> {
        unsupported("a tuple struct")
    }
    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleVariant, Unsupported> {
        unsupported("an enum")
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, Unsupported> {
        unsupported("a map")
    }
    fn serialize_struct(self, _: &'static str, _: usize) -> Result<StructRecorder, Unsupported> {
        Ok(StructRecorder(Vec::new()))
    }
    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStructVariant, Unsupported> {
        unsupported("an enum")
    }
}

struct SeqRecorder(Option<Layout>);

impl SerializeSeq for SeqRecorder {
    type Ok = Layout;
    type Error = Unsupported;
    fn serialize_element<T: ?Sized + Serialize>(&mut self, value: &T) -> Result<(), Unsupported> {
        let element = value.serialize(Recorder)?;
        match &self.0 {
            Some(seen) if *seen != element => unsupported("a sequence of mixed layouts"),
            _ => {
                self.0 = Some(element);
                Ok(())
            }
        }
    }
    fn end(self) -> Result<Layout, Unsupported> {
        match self.0 {
            Some(Layout::Type(t)) => Ok(Layout::Type(format!("{t}[]"))),
            Some(Layout::Fields(_)) => unsupported("a sequence of structs"),
            None => Err(Unsupported(
                "an empty sequence: give the sample one element".into(),
            )),
        }
    }
}

struct StructRecorder(Vec<(String, String)>);

impl SerializeStruct for StructRecorder {
    type Ok = Layout;
    type Error = Unsupported;
    fn serialize_field<T: ?Sized + Serialize>(
        &mut self,
        key: &'static str,
        value: &T,
    ) -> Result<(), Unsupported> {
        match value.serialize(Recorder)? {
            Layout::Type(t) => {
                self.0.push((t, key.into()));
                Ok(())
            }
            Layout::Fields(_) => unsupported("a nested struct"),
        }
    }
    fn end(self) -> Result<Layout, Unsupported> {
        Ok(Layout::Fields(self.0))
    }
}

fn fields(value: &impl Serialize) -> Vec<(String, String)> {
    match value.serialize(Recorder).unwrap() {
        Layout::Fields(f) => f,
        Layout::Type(t) => panic!("not a struct: {t}"),
    }
}

fn action_file() -> Vec<Section> {
    let path = package_dir().join(format!("action/{}.action", navigate::NAME));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let sections = parse_action(&text);
    assert_eq!(sections.len(), 3, "goal, result and feedback");
    sections
}

#[test]
fn goal_result_and_feedback_match_the_action_file_field_by_field() {
    let sections = action_file();
    // Sequences need one element for their element type to show.
    let goal = Goal {
        heads: vec![21, 12],
        ..Goal::default()
    };
    assert_eq!(fields(&goal), sections[0].fields, "goal");
    assert_eq!(fields(&NavResult::default()), sections[1].fields, "result");
    assert_eq!(fields(&Feedback::default()), sections[2].fields, "feedback");
}

#[test]
fn the_outcome_constants_are_the_outcomes_the_robot_reports() {
    let sections = action_file();
    let constants: Vec<(String, String)> = sections[1]
        .constants
        .iter()
        .map(|(t, name, value)| {
            assert_eq!(t, "string", "{name}");
            (name.clone(), value.clone())
        })
        .collect();
    let ours: Vec<(String, String)> = [
        Outcome::Stopped,
        Outcome::Canceled,
        Outcome::Preempted,
        Outcome::Aborted,
    ]
    .iter()
    .map(|o| {
        (
            format!("OUTCOME_{}", o.as_str().to_uppercase()),
            o.as_str().to_string(),
        )
    })
    .collect();
    assert_eq!(constants, ours);
    assert!(sections[0].constants.is_empty() && sections[2].constants.is_empty());
}

#[test]
fn the_package_builds_the_action_under_the_robots_names() {
    let dir = package_dir();
    let manifest = std::fs::read_to_string(dir.join("package.xml")).unwrap();
    assert!(
        manifest.contains(&format!("<name>{}</name>", navigate::PACKAGE)),
        "package.xml names the package {}",
        navigate::PACKAGE
    );
    for needed in [
        "<member_of_group>rosidl_interface_packages</member_of_group>",
        "<buildtool_depend>rosidl_default_generators</buildtool_depend>",
        "<depend>action_msgs</depend>",
    ] {
        assert!(manifest.contains(needed), "package.xml lacks {needed}");
    }
    let cmake = std::fs::read_to_string(dir.join("CMakeLists.txt")).unwrap();
    assert!(cmake.contains(&format!("project({})", navigate::PACKAGE)));
    assert!(cmake.contains(&format!("\"action/{}.action\"", navigate::NAME)));
    let t = navigate::action_type();
    assert_eq!(
        (t.package_name(), t.type_name()),
        (navigate::PACKAGE, navigate::NAME)
    );
}

#[test]
fn the_parser_reads_fields_constants_and_sections() {
    let s = parse_action("# c\nint32 a # x\n---\nstring K=\"v\"\nfloat64[] b\n---\n");
    assert_eq!(s[0].fields, [("int32".to_string(), "a".to_string())]);
    assert_eq!(
        s[1].constants,
        [("string".to_string(), "K".to_string(), "v".to_string())]
    );
    assert_eq!(s[1].fields, [("float64[]".to_string(), "b".to_string())]);
    assert!(s[2].fields.is_empty());
}
