//! Between ROS messages and the runtime's types: odometry to a pose, a point cloud or a laser
//! scan to robot-frame points, an image to an RGB frame; a command to a `Twist`, the costmap to an
//! `OccupancyGrid`, planar poses to a `Path`. Every decoder checks what it reads against the message's own sizes and returns
//! an error instead of indexing past them, so a malformed message is refused, never a panic.

use nalgebra::{Isometry3, Point3, Quaternion as NQuaternion, Translation3, UnitQuaternion};

use super::msg::{
    self, CompressedImage, Header, Image, LaserScan, MapMetaData, OccupancyGrid, Odometry,
    PointCloud2, PointField,
};
use crate::costmap::{Costmap, GRID};
use crate::geometry::{Pose2, yaw};
use crate::kinematics::Twist;
use crate::robot::CameraFrame;

/// Why a message was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// A pose or orientation component is NaN or infinite, or the quaternion has no length.
    #[error("odometry: {0}")]
    Pose(&'static str),
    /// The cloud has no FLOAT32 field of this name.
    #[error("point cloud: no float32 field `{0}`")]
    MissingField(&'static str),
    /// The cloud's sizes do not fit together.
    #[error("point cloud: {0}")]
    CloudLayout(String),
    /// The scan's angles or sizes are unusable.
    #[error("laser scan: {0}")]
    Scan(String),
    /// The image's sizes or encoding are unusable.
    #[error("image: {0}")]
    Image(String),
}

/// The odometry pose (`pose.pose`, the child frame in the header's frame).
pub fn odometry_pose(odom: &Odometry) -> Result<Isometry3<f64>, DecodeError> {
    let p = odom.pose.pose.position;
    let q = odom.pose.pose.orientation;
    if ![p.x, p.y, p.z].iter().all(|v| v.is_finite()) {
        return Err(DecodeError::Pose("position is not finite"));
    }
    let quat = NQuaternion::new(q.w, q.x, q.y, q.z);
    let norm = quat.norm();
    if !(norm.is_finite() && norm > 1e-9) {
        return Err(DecodeError::Pose(
            "orientation is not a finite, non-zero quaternion",
        ));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(p.x, p.y, p.z),
        UnitQuaternion::from_quaternion(quat),
    ))
}

/// Appends the cloud's finite points, moved into the robot frame by `extrinsic`, to `out`.
/// Reads the `x`, `y`, `z` FLOAT32 fields at their offsets, any point step, either byte order,
/// row by row (`row_step` may pad rows). Returns how many points were appended.
pub fn cloud_points(
    cloud: &PointCloud2,
    extrinsic: &Isometry3<f32>,
    out: &mut Vec<Point3<f32>>,
) -> Result<usize, DecodeError> {
    let offset = |name: &'static str| {
        cloud
            .fields
            .iter()
            .find(|f| f.name == name && f.datatype == PointField::FLOAT32 && f.count >= 1)
            .map(|f| f.offset as usize)
            .ok_or(DecodeError::MissingField(name))
    };
    let (ox, oy, oz) = (offset("x")?, offset("y")?, offset("z")?);
    let step = cloud.point_step as usize;
    let (width, height) = (cloud.width as usize, cloud.height as usize);
    let row_step = cloud.row_step as usize;
    let layout = |what: String| Err(DecodeError::CloudLayout(what));
    if ox.max(oy).max(oz) + 4 > step {
        return layout(format!("a field ends beyond point_step {step}"));
    }
    let Some(row_bytes) = width.checked_mul(step) else {
        return layout(format!("width {width} × point_step {step} overflows"));
    };
    if row_bytes > row_step {
        return layout(format!(
            "row_step {row_step} < width {width} × point_step {step}"
        ));
    }
    match row_step.checked_mul(height) {
        Some(need) if need <= cloud.data.len() => {}
        _ => {
            return layout(format!(
                "{} data bytes for {height} rows of row_step {row_step}",
                cloud.data.len()
            ));
        }
    }
    let read = |bytes: &[u8], at: usize| {
        let b = [bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]];
        if cloud.is_bigendian {
            f32::from_be_bytes(b)
        } else {
            f32::from_le_bytes(b)
        }
    };
    let before = out.len();
    for row in cloud.data.chunks_exact(row_step.max(1)).take(height) {
        for point in row[..row_bytes].chunks_exact(step.max(1)) {
            let p = Point3::new(read(point, ox), read(point, oy), read(point, oz));
            // Unorganised drivers mark missing returns with NaN even when `is_dense` is set.
            if p.coords.iter().all(|v| v.is_finite()) {
                out.push(extrinsic.transform_point(&p));
            }
        }
    }
    Ok(out.len() - before)
}

/// Appends the scan's valid returns (within `[range_min, range_max]`), in the scanner's plane
/// and moved into the robot frame by `extrinsic` (whose z is the scanner's height), to `out`.
pub fn scan_points(
    scan: &LaserScan,
    extrinsic: &Isometry3<f32>,
    out: &mut Vec<Point3<f32>>,
) -> Result<usize, DecodeError> {
    if !(scan.angle_min.is_finite() && scan.angle_increment.is_finite()) {
        return Err(DecodeError::Scan(
            "angle_min or angle_increment is not finite".into(),
        ));
    }
    if scan.ranges.len() > 1 && scan.angle_increment == 0.0 {
        return Err(DecodeError::Scan(format!(
            "{} ranges with angle_increment 0",
            scan.ranges.len()
        )));
    }
    let before = out.len();
    for (k, &r) in scan.ranges.iter().enumerate() {
        if !(r.is_finite() && r >= scan.range_min && r <= scan.range_max) {
            continue;
        }
        let a = scan.angle_min + k as f32 * scan.angle_increment;
        let p = Point3::new(r * a.cos(), r * a.sin(), 0.0);
        out.push(extrinsic.transform_point(&p));
    }
    Ok(out.len() - before)
}

/// An `rgb8` or `bgr8` image as an RGB frame (rows may be padded: `step` ≥ 3 · width).
pub fn image_frame(img: &Image) -> Result<CameraFrame, DecodeError> {
    let bgr = match img.encoding.as_str() {
        "rgb8" => false,
        "bgr8" => true,
        other => {
            return Err(DecodeError::Image(format!(
                "encoding `{other}` (rgb8 or bgr8 expected)"
            )));
        }
    };
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    if w == 0 || h == 0 {
        return Err(DecodeError::Image(format!("{w} × {h} pixels")));
    }
    let row = w
        .checked_mul(3)
        .filter(|&r| r <= step)
        .ok_or_else(|| DecodeError::Image(format!("step {step} < 3 × width {w}")))?;
    if step.checked_mul(h).is_none_or(|n| n > img.data.len()) {
        return Err(DecodeError::Image(format!(
            "{} data bytes for {h} rows of step {step}",
            img.data.len()
        )));
    }
    let mut rgb = Vec::with_capacity(row * h);
    for line in img.data.chunks_exact(step).take(h) {
        let line = &line[..row];
        if bgr {
            rgb.extend(line.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]]));
        } else {
            rgb.extend_from_slice(line);
        }
    }
    Ok(CameraFrame {
        width: img.width,
        height: img.height,
        rgb,
    })
}

/// A JPEG or PNG `CompressedImage` as an RGB frame. The format is read from the bytes, not the
/// `format` string, which drivers fill inconsistently (`jpeg`, `rgb8; jpeg compressed bgr8`).
pub fn compressed_frame(img: &CompressedImage) -> Result<CameraFrame, DecodeError> {
    let format = image::guess_format(&img.data)
        .map_err(|e| DecodeError::Image(format!("unknown compressed format: {e}")))?;
    if !matches!(format, image::ImageFormat::Jpeg | image::ImageFormat::Png) {
        return Err(DecodeError::Image(format!(
            "{format:?} (JPEG or PNG expected)"
        )));
    }
    let decoded = image::load_from_memory_with_format(&img.data, format)
        .map_err(|e| DecodeError::Image(format!("{format:?}: {e}")))?
        .into_rgb8();
    Ok(CameraFrame {
        width: decoded.width(),
        height: decoded.height(),
        rgb: decoded.into_raw(),
    })
}

/// A planar command as `geometry_msgs/Twist` (x forward, yaw rate about +z; REP 103).
pub fn twist_msg(cmd: Twist) -> msg::Twist {
    msg::Twist {
        linear: msg::Vector3 {
            x: cmd.v,
            ..msg::Vector3::default()
        },
        angular: msg::Vector3 {
            z: cmd.omega,
            ..msg::Vector3::default()
        },
    }
}

/// Planar poses (the odometry frame) as a `nav_msgs/Path` with `header`: z = 0, yaw about +z.
pub fn path_msg<'a>(header: Header, poses: impl IntoIterator<Item = &'a Pose2>) -> msg::Path {
    msg::Path {
        poses: poses
            .into_iter()
            .map(|p| {
                let half = yaw(p) / 2.0;
                msg::PoseStamped {
                    header: header.clone(),
                    pose: msg::Pose {
                        position: msg::Point {
                            x: p.translation.x,
                            y: p.translation.y,
                            z: 0.0,
                        },
                        orientation: msg::Quaternion {
                            x: 0.0,
                            y: 0.0,
                            z: half.sin(),
                            w: half.cos(),
                        },
                    },
                }
            })
            .collect(),
        header,
    }
}

/// The inflated costmap as an `OccupancyGrid` in the robot's own frame (`header.frame_id` =
/// the base frame): the map is ego-centric, so its origin is the fixed corner (−3.2 m, −3.2 m)
/// of the base frame. Cells are row-major from that corner with columns along +x and rows along
/// +y, which is the costmap's raw layout; values 0..1 become 0..100.
pub fn occupancy_grid(costmap: &Costmap, header: Header) -> OccupancyGrid {
    let resolution = costmap.config().resolution_m;
    let half = resolution * (GRID / 2) as f32;
    OccupancyGrid {
        info: MapMetaData {
            map_load_time: header.stamp,
            resolution,
            width: GRID as u32,
            height: GRID as u32,
            origin: msg::Pose {
                position: msg::Point {
                    x: f64::from(-half),
                    y: f64::from(-half),
                    z: 0.0,
                },
                orientation: msg::Quaternion::default(),
            },
        },
        header,
        data: costmap
            .inflated()
            .iter()
            .map(|&c| (c.clamp(0.0, 1.0) * 100.0).round() as i8)
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::costmap::CostmapConfig;
    use crate::geometry::pose2;

    fn field(name: &str, offset: u32) -> PointField {
        PointField {
            name: name.into(),
            offset,
            datatype: PointField::FLOAT32,
            count: 1,
        }
    }

    /// A cloud with x, y, z at offsets 0, 4, 8 and an intensity after them (point step 16), in
    /// rows of `per_row` points.
    fn cloud(points: &[[f32; 3]], per_row: usize, bigendian: bool) -> PointCloud2 {
        let mut data = Vec::new();
        for p in points {
            for v in [p[0], p[1], p[2], 7.0] {
                data.extend(if bigendian {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                });
            }
        }
        PointCloud2 {
            height: (points.len() / per_row) as u32,
            width: per_row as u32,
            fields: vec![
                field("x", 0),
                field("y", 4),
                field("z", 8),
                field("intensity", 12),
            ],
            is_bigendian: bigendian,
            point_step: 16,
            row_step: 16 * per_row as u32,
            data,
            ..PointCloud2::default()
        }
    }

    #[test]
    fn cloud_fields_are_read_at_their_offsets_in_either_byte_order() {
        let lifted = Isometry3::translation(0.0, 0.0, 0.5);
        for bigendian in [false, true] {
            let c = cloud(
                &[
                    [1.0, 2.0, 0.1],
                    [f32::NAN, 0.0, 0.0],
                    [3.0, -1.0, 0.2],
                    [0.5, 0.5, 0.5],
                ],
                2,
                bigendian,
            );
            let mut out = vec![Point3::new(9.0, 9.0, 9.0)];
            assert_eq!(cloud_points(&c, &lifted, &mut out).unwrap(), 3);
            assert_eq!(
                out[0],
                Point3::new(9.0, 9.0, 9.0),
                "appends, keeps what was there"
            );
            assert_eq!(out[1], Point3::new(1.0, 2.0, 0.6));
            assert_eq!(out[2], Point3::new(3.0, -1.0, 0.7));
        }
    }

    #[test]
    fn cloud_fields_in_any_order_and_padded_rows() {
        // z first, then x, then y, with 4 bytes of padding per point and 8 per row.
        let mut c = PointCloud2 {
            height: 2,
            width: 1,
            fields: vec![field("z", 0), field("x", 4), field("y", 8)],
            point_step: 16,
            row_step: 24,
            ..PointCloud2::default()
        };
        for (x, y, z) in [(1.0f32, 2.0f32, 3.0f32), (4.0, 5.0, 6.0)] {
            for v in [z, x, y, 0.0] {
                c.data.extend(v.to_le_bytes());
            }
            c.data.extend([0u8; 8]);
        }
        let mut out = Vec::new();
        cloud_points(&c, &Isometry3::identity(), &mut out).unwrap();
        assert_eq!(
            out,
            vec![Point3::new(1.0, 2.0, 3.0), Point3::new(4.0, 5.0, 6.0)]
        );
    }

    #[test]
    fn malformed_clouds_are_refused() {
        let good = cloud(&[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], 2, false);
        let mut out = Vec::new();
        let mut short = good.clone();
        short.data.truncate(20);
        assert!(matches!(
            cloud_points(&short, &Isometry3::identity(), &mut out),
            Err(DecodeError::CloudLayout(_))
        ));
        let mut no_z = good.clone();
        no_z.fields.retain(|f| f.name != "z");
        assert_eq!(
            cloud_points(&no_z, &Isometry3::identity(), &mut out),
            Err(DecodeError::MissingField("z"))
        );
        let mut f64_x = good.clone();
        f64_x.fields[0].datatype = PointField::FLOAT64;
        assert_eq!(
            cloud_points(&f64_x, &Isometry3::identity(), &mut out),
            Err(DecodeError::MissingField("x"))
        );
        let mut tiny_step = good.clone();
        tiny_step.point_step = 8;
        assert!(cloud_points(&tiny_step, &Isometry3::identity(), &mut out).is_err());
        let mut huge = good.clone();
        huge.width = u32::MAX;
        huge.height = u32::MAX;
        huge.row_step = u32::MAX;
        assert!(cloud_points(&huge, &Isometry3::identity(), &mut out).is_err());
        let mut zero_step = good;
        zero_step.point_step = 0;
        assert!(cloud_points(&zero_step, &Isometry3::identity(), &mut out).is_err());
        assert!(out.is_empty());
    }

    #[test]
    fn scan_returns_become_points_at_the_scanner_height() {
        let scan = LaserScan {
            angle_min: 0.0,
            angle_increment: std::f32::consts::FRAC_PI_2,
            range_min: 0.1,
            range_max: 10.0,
            ranges: vec![1.0, 2.0, f32::INFINITY, 0.05],
            ..LaserScan::default()
        };
        let mut out = Vec::new();
        let n = scan_points(&scan, &Isometry3::translation(0.0, 0.0, 0.3), &mut out).unwrap();
        assert_eq!(n, 2);
        assert!((out[0] - Point3::new(1.0, 0.0, 0.3)).norm() < 1e-6);
        assert!((out[1] - Point3::new(0.0, 2.0, 0.3)).norm() < 1e-6);
        let flat = LaserScan {
            angle_increment: 0.0,
            ..scan
        };
        assert!(scan_points(&flat, &Isometry3::identity(), &mut out).is_err());
    }

    #[test]
    fn images_in_rgb8_and_bgr8_with_padded_rows() {
        let mut img = Image {
            width: 2,
            height: 1,
            encoding: "bgr8".into(),
            step: 8,
            data: vec![1, 2, 3, 4, 5, 6, 0, 0],
            ..Image::default()
        };
        assert_eq!(image_frame(&img).unwrap().rgb, vec![3, 2, 1, 6, 5, 4]);
        img.encoding = "rgb8".into();
        assert_eq!(image_frame(&img).unwrap().rgb, vec![1, 2, 3, 4, 5, 6]);
        img.encoding = "mono16".into();
        assert!(image_frame(&img).is_err());
        img.encoding = "rgb8".into();
        img.data.truncate(5);
        assert!(image_frame(&img).is_err());
        img.step = 4;
        assert!(image_frame(&img).is_err(), "step below 3 × width");
    }

    #[test]
    fn compressed_png_and_jpeg_decode_and_garbage_does_not() {
        let pixels: Vec<u8> = (0..4 * 3 * 3).map(|k| (k * 7) as u8).collect();
        let rgb = image::RgbImage::from_raw(4, 3, pixels.clone()).unwrap();
        for format in [image::ImageFormat::Png, image::ImageFormat::Jpeg] {
            let mut bytes = std::io::Cursor::new(Vec::new());
            rgb.write_to(&mut bytes, format).unwrap();
            let frame = compressed_frame(&CompressedImage {
                format: "whatever".into(),
                data: bytes.into_inner(),
                ..CompressedImage::default()
            })
            .unwrap();
            assert_eq!((frame.width, frame.height, frame.rgb.len()), (4, 3, 36));
            if format == image::ImageFormat::Png {
                assert_eq!(frame.rgb, pixels);
            }
        }
        let garbage = CompressedImage {
            data: vec![0xFF, 0xD8, 0xFF, 0, 1, 2],
            ..CompressedImage::default()
        };
        assert!(compressed_frame(&garbage).is_err());
        assert!(compressed_frame(&CompressedImage::default()).is_err());
    }

    #[test]
    fn odometry_refuses_nan_and_zero_quaternions() {
        let mut odom = Odometry::default();
        odom.pose.pose.position.x = 2.0;
        // A quarter turn left about +z, not normalised.
        odom.pose.pose.orientation = msg::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 2.0,
            w: 2.0,
        };
        let pose = odometry_pose(&odom).unwrap();
        assert!((pose.translation.x - 2.0).abs() < 1e-12);
        assert!((pose.rotation.euler_angles().2 - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        odom.pose.pose.orientation = msg::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 0.0,
        };
        assert!(odometry_pose(&odom).is_err());
        odom.pose.pose.orientation = msg::Quaternion::default();
        odom.pose.pose.position.y = f64::NAN;
        assert!(odometry_pose(&odom).is_err());
    }

    #[test]
    fn paths_carry_each_pose_with_its_yaw_in_the_header_frame() {
        let header = Header {
            stamp: msg::Time { sec: 3, nanosec: 0 },
            frame_id: "odom".into(),
        };
        let poses = [
            pose2(1.0, -2.0, 0.0),
            pose2(1.5, -2.0, std::f64::consts::FRAC_PI_2),
        ];
        let path = path_msg(header.clone(), &poses);
        assert_eq!(path.header, header);
        assert_eq!(path.poses.len(), 2);
        assert!(path.poses.iter().all(|p| p.header == header));
        let q = path.poses[1].pose.orientation;
        assert!((q.z - 0.5f64.sqrt()).abs() < 1e-12 && (q.w - 0.5f64.sqrt()).abs() < 1e-12);
        assert_eq!(
            (path.poses[1].pose.position.x, path.poses[1].pose.position.y),
            (1.5, -2.0)
        );
        assert!(path_msg(header, &[]).poses.is_empty());
    }

    #[test]
    fn the_grid_has_the_costmaps_layout() {
        let mut costmap = Costmap::new(CostmapConfig::default()).unwrap();
        // One obstacle 1 m ahead and 0.5 m to the left.
        costmap.update(&pose2(0.0, 0.0, 0.0), &[Point3::new(1.0, 0.5, 0.5)]);
        let grid = occupancy_grid(&costmap, Header::default());
        assert_eq!((grid.info.width, grid.info.height), (128, 128));
        assert_eq!(grid.data.len(), 128 * 128);
        let (row, col) = costmap.raw_cell(1.0, 0.5).unwrap();
        assert_eq!(grid.data[row * 128 + col], 100);
        // The cell's centre, from the grid's own origin and resolution, is the obstacle.
        let r = f64::from(grid.info.resolution);
        let x = grid.info.origin.position.x + (col as f64 + 0.5) * r;
        let y = grid.info.origin.position.y + (row as f64 + 0.5) * r;
        assert!((x - 1.0).abs() <= r && (y - 0.5).abs() <= r, "({x}, {y})");
        assert!(grid.data.iter().all(|&v| (0..=100).contains(&v)));
    }
}
