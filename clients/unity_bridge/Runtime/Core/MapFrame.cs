// Unity's world (left-handed, y up, z forward, x right; a positive rotation about +y turns
// clockwise seen from above) to the protocol's map frame (right-handed ROS convention, z up:
// x, y in metres on the floor, yaw in radians counter-clockwise from +x).
//
// The axes follow ROS-TCP-Connector's FLU conversion, which SEAN 2.0 uses for /tf and
// /social_sim/agent_positions: map.x = unity.z, map.y = -unity.x, map.z = unity.y. Poses are
// first expressed in an optional "map origin" Transform (the Unity pose of the map's origin) so a
// lab whose map is offset or rotated from the Unity world can line them up.
using System;

namespace SeanTogether.Protocol
{
    /// <summary>A rotation as Unity stores it (x, y, z, w), in double precision.</summary>
    public struct Quat
    {
        public double X, Y, Z, W;

        public Quat(double x, double y, double z, double w) { X = x; Y = y; Z = z; W = w; }

        public static readonly Quat Identity = new Quat(0, 0, 0, 1);

        /// <summary>A rotation about Unity's +y axis (what Transform.eulerAngles.y means).</summary>
        public static Quat AboutUp(double degrees)
        {
            double half = degrees * Math.PI / 360.0;
            return new Quat(0, Math.Sin(half), 0, Math.Cos(half));
        }

        public Quat Inverse()
        {
            double n = X * X + Y * Y + Z * Z + W * W;
            if (n < 1e-12) throw new InvalidOperationException("a zero quaternion has no inverse");
            return new Quat(-X / n, -Y / n, -Z / n, W / n);
        }

        public static Quat operator *(Quat a, Quat b)
        {
            return new Quat(
                a.W * b.X + a.X * b.W + a.Y * b.Z - a.Z * b.Y,
                a.W * b.Y - a.X * b.Z + a.Y * b.W + a.Z * b.X,
                a.W * b.Z + a.X * b.Y - a.Y * b.X + a.Z * b.W,
                a.W * b.W - a.X * b.X - a.Y * b.Y - a.Z * b.Z);
        }

        public Vec3 Rotate(Vec3 v)
        {
            // v' = q v q*, expanded (q assumed unit length, as Unity keeps it).
            double tx = 2 * (Y * v.Z - Z * v.Y);
            double ty = 2 * (Z * v.X - X * v.Z);
            double tz = 2 * (X * v.Y - Y * v.X);
            return new Vec3(v.X + W * tx + (Y * tz - Z * ty),
                            v.Y + W * ty + (Z * tx - X * tz),
                            v.Z + W * tz + (X * ty - Y * tx));
        }
    }

    public struct Vec3
    {
        public double X, Y, Z;

        public Vec3(double x, double y, double z) { X = x; Y = y; Z = z; }

        public static Vec3 operator -(Vec3 a, Vec3 b) { return new Vec3(a.X - b.X, a.Y - b.Y, a.Z - b.Z); }
        public static Vec3 operator +(Vec3 a, Vec3 b) { return new Vec3(a.X + b.X, a.Y + b.Y, a.Z + b.Z); }
    }

    /// <summary>x, y (metres) and yaw (radians, CCW from +x) in the map frame.</summary>
    public struct MapPose
    {
        public double X, Y, Yaw;

        public MapPose(double x, double y, double yaw) { X = x; Y = y; Yaw = yaw; }
    }

    /// <summary>The conversion, given where the map's origin lies in the Unity world.</summary>
    public sealed class MapFrame
    {
        private readonly Vec3 _originPosition;
        private readonly Quat _originRotation;
        private readonly Quat _originInverse;

        /// <summary>The map's origin at the Unity world's origin, axes as documented above.</summary>
        public static readonly MapFrame UnityWorld = new MapFrame(new Vec3(0, 0, 0), Quat.Identity);

        public MapFrame(Vec3 originPosition, Quat originRotation)
        {
            _originPosition = originPosition;
            _originRotation = originRotation;
            _originInverse = originRotation.Inverse();
        }

        /// <summary>A Unity world pose to the map frame; yaw from the object's forward (+z) axis.</summary>
        public MapPose ToMap(Vec3 position, Quat rotation)
        {
            Vec3 p = _originInverse.Rotate(position - _originPosition);
            Vec3 forward = (_originInverse * rotation).Rotate(new Vec3(0, 0, 1));
            return new MapPose(p.Z, -p.X, Math.Atan2(-forward.X, forward.Z));
        }

        /// <summary>Heading of a head: its forward axis on the floor. Looking straight down or up,
        /// the forward axis has no horizontal part, so the top of the head gives the heading.</summary>
        public double HeadYaw(Quat rotation)
        {
            Quat local = _originInverse * rotation;
            Vec3 f = local.Rotate(new Vec3(0, 0, 1));
            if (f.X * f.X + f.Z * f.Z < 1e-6)
            {
                Vec3 up = local.Rotate(new Vec3(0, 1, 0));
                f = f.Y < 0 ? up : new Vec3(-up.X, -up.Y, -up.Z);
            }
            return Math.Atan2(-f.X, f.Z);
        }

        /// <summary>A direction in the Unity world to map yaw (CCW from +x) and pitch (up positive).</summary>
        public void DirectionToMap(Vec3 worldDirection, out double yaw, out double pitch)
        {
            Vec3 d = _originInverse.Rotate(worldDirection);
            double horizontal = Math.Sqrt(d.X * d.X + d.Z * d.Z);
            yaw = Math.Atan2(-d.X, d.Z);
            pitch = Math.Atan2(d.Y, horizontal);
        }

        /// <summary>SRanipal's gaze direction (right-handed, in the headset's frame) to map yaw and
        /// pitch: x flips into Unity's left-handed frame (the SDK's own GetGazeRay does the same),
        /// then the head's world rotation turns it into the world.</summary>
        public void SdkGazeToMap(double sdkX, double sdkY, double sdkZ, Quat headRotation, out double yaw, out double pitch)
        {
            DirectionToMap(headRotation.Rotate(new Vec3(-sdkX, sdkY, sdkZ)), out yaw, out pitch);
        }

        /// <summary>A map pose (from task_started) to a Unity world position on the floor (y = 0 in
        /// the origin's frame) and a rotation about the origin's up axis.</summary>
        public void ToUnity(MapPose pose, out Vec3 position, out Quat rotation)
        {
            position = _originPosition + _originRotation.Rotate(new Vec3(-pose.Y, 0, pose.X));
            rotation = _originRotation * Quat.AboutUp(-pose.Yaw * 180.0 / Math.PI);
        }

        public static double WrapAngle(double radians)
        {
            double a = Math.IEEERemainder(radians, 2 * Math.PI);
            return a <= -Math.PI ? a + 2 * Math.PI : a;
        }
    }
}
