// Client-to-server messages of the wire protocol, version 1 (docs/wire-protocol.md and
// docs/wire-schema.json in the sean-together repository are the contract).
using System;
using System.Collections.Generic;
using System.Text.RegularExpressions;
using SeanTogether.Json;

namespace SeanTogether.Protocol
{
    public static class WireProtocol
    {
        public const int Version = 1;
        public const int MaxFramesPerMessage = 2000;
        public const int MaxMessageBytes = 2 * 1024 * 1024;
        public const double MaxDriftPpm = 1000.0;

        // Close codes (docs/wire-protocol.md, "Connecting").
        public const int CloseUnsupportedVersion = 4400;
        public const int CloseUnauthenticated = 4401;
        public const int CloseForbidden = 4403;
        public const int CloseHelloTimeout = 4408;
        public const int CloseReplaced = 4409;
        public const int CloseSilent = 4410; // nothing received for the server's client_timeout_s
    }

    public enum StreamKind { RobotPose, ParticipantPose, Pedestrians, Gaze, Face, Occupancy, Goal }

    public static class StreamKinds
    {
        public static string WireName(StreamKind kind)
        {
            switch (kind)
            {
                case StreamKind.RobotPose: return "robot_pose";
                case StreamKind.ParticipantPose: return "participant_pose";
                case StreamKind.Pedestrians: return "pedestrians";
                case StreamKind.Gaze: return "gaze";
                case StreamKind.Face: return "face";
                case StreamKind.Occupancy: return "occupancy";
                case StreamKind.Goal: return "goal";
                default: throw new ArgumentOutOfRangeException("kind");
            }
        }
    }

    /// <summary>One stream the world announces: frames of other streams are refused.</summary>
    public sealed class StreamInfo
    {
        private static readonly Regex NamePattern = new Regex("^[a-z][a-z0-9_]{0,47}$", RegexOptions.CultureInvariant);

        public string Name { get; }
        public StreamKind Kind { get; }
        /// <summary>Nominal rate (Hz), or null for streams sent on change.</summary>
        public double? RateHz { get; }

        public StreamInfo(string name, StreamKind kind, double? rateHz = null)
        {
            if (name == null || !NamePattern.IsMatch(name))
                throw new ArgumentException("a stream name is 1-48 of a-z, 0-9, _ and starts with a letter: '" + name + "'", "name");
            if (rateHz.HasValue && !(rateHz.Value > 0 && !double.IsInfinity(rateHz.Value)))
                throw new ArgumentException("rate_hz must be a positive number", "rateHz");
            Name = name;
            Kind = kind;
            RateHz = rateHz;
        }

        /// <summary>The streams the SEAN bridge sends, named after their kinds.</summary>
        public static List<StreamInfo> Standard()
        {
            return new List<StreamInfo>
            {
                new StreamInfo("robot_pose", StreamKind.RobotPose, 60),
                new StreamInfo("participant_pose", StreamKind.ParticipantPose, 60),
                new StreamInfo("pedestrians", StreamKind.Pedestrians, 60),
                new StreamInfo("gaze", StreamKind.Gaze, 120),
                new StreamInfo("face", StreamKind.Face, 60),
                new StreamInfo("occupancy", StreamKind.Occupancy),
                new StreamInfo("goal", StreamKind.Goal),
            };
        }

        /// <summary>The bridge's streams when a robot client (the ROS adapter) is in the session:
        /// the participant only. The robot, the pedestrians, the map and the goal are the robot's
        /// (docs/robot.md: a stream belongs to the role that announces it first).</summary>
        public static List<StreamInfo> ParticipantOnly()
        {
            return new List<StreamInfo>
            {
                new StreamInfo("participant_pose", StreamKind.ParticipantPose, 60),
                new StreamInfo("gaze", StreamKind.Gaze, 120),
                new StreamInfo("face", StreamKind.Face, 60),
            };
        }
    }

    public struct PedestrianPose
    {
        public string Id;
        public double X, Y, Yaw;

        public PedestrianPose(string id, double x, double y, double yaw) { Id = id; X = x; Y = y; Yaw = yaw; }
    }

    /// <summary>The `data` of one frame, already encoded, tagged with the stream kind it fits.
    /// Only the factory methods make one, so every frame's data matches its kind's schema.</summary>
    public struct FrameData
    {
        public StreamKind Kind { get; }
        public string Json { get; }

        private FrameData(StreamKind kind, string json) { Kind = kind; Json = json; }

        public static FrameData RobotPose(double x, double y, double yaw)
        {
            var w = new JsonWriter(64).BeginObject();
            w.Name("x").Number(x).Name("y").Number(y).Name("yaw").Number(yaw);
            return new FrameData(StreamKind.RobotPose, w.EndObject().ToString());
        }

        /// <summary>Body and head heading, both absolute in the map frame (radians CCW from +x).</summary>
        public static FrameData ParticipantPose(double x, double y, double yaw, double? headYaw)
        {
            var w = new JsonWriter(80).BeginObject();
            w.Name("x").Number(x).Name("y").Number(y).Name("yaw").Number(yaw);
            w.Name("head_yaw");
            if (headYaw.HasValue) w.Number(headYaw.Value); else w.Null();
            return new FrameData(StreamKind.ParticipantPose, w.EndObject().ToString());
        }

        public static FrameData Pedestrians(IList<PedestrianPose> agents)
        {
            if (agents == null) throw new ArgumentNullException("agents");
            var w = new JsonWriter(32 + 64 * agents.Count).BeginObject().Name("agents").BeginArray();
            foreach (PedestrianPose a in agents)
            {
                if (a.Id == null) throw new ArgumentException("every pedestrian needs an id");
                w.BeginObject().Name("id").String(a.Id).Name("x").Number(a.X).Name("y").Number(a.Y)
                    .Name("yaw").Number(a.Yaw).EndObject();
            }
            return new FrameData(StreamKind.Pedestrians, w.EndArray().EndObject().ToString());
        }

        /// <summary>Combined gaze direction in the map frame: yaw CCW from +x, pitch up positive.</summary>
        public static FrameData Gaze(double yaw, double pitch, bool valid)
        {
            var w = new JsonWriter(64).BeginObject();
            w.Name("yaw").Number(yaw).Name("pitch").Number(pitch).Name("valid").Bool(valid);
            return new FrameData(StreamKind.Gaze, w.EndObject().ToString());
        }

        /// <summary>The 73 facial features in FacialFeatures.Names order.</summary>
        public static FrameData Face(float[] values, bool eyeValid, bool lipValid)
        {
            if (values == null || values.Length != FacialFeatures.Count)
                throw new ArgumentException("a face frame has exactly " + FacialFeatures.Count + " values", "values");
            var w = new JsonWriter(16 * FacialFeatures.Count).BeginObject().Name("values").BeginArray();
            for (int k = 0; k < values.Length; k++) w.Number(values[k]);
            w.EndArray().Name("eye_valid").Bool(eyeValid).Name("lip_valid").Bool(lipValid);
            return new FrameData(StreamKind.Face, w.EndObject().ToString());
        }

        /// <summary>As nav_msgs/OccupancyGrid: row-major from the origin, 0 free .. 100 occupied, -1 unknown.</summary>
        public static FrameData Occupancy(double resolution, int width, int height, double originX, double originY,
                                          double originYaw, IList<sbyte> cells)
        {
            if (!(resolution > 0)) throw new ArgumentException("resolution must be positive", "resolution");
            if (width <= 0 || height <= 0) throw new ArgumentException("width and height must be positive");
            if (cells == null || cells.Count != (long)width * height)
                throw new ArgumentException("cells must hold width * height values", "cells");
            var w = new JsonWriter(64 + 3 * cells.Count).BeginObject();
            w.Name("resolution").Number(resolution).Name("width").Number(width).Name("height").Number(height);
            w.Name("origin").BeginObject().Name("x").Number(originX).Name("y").Number(originY)
                .Name("yaw").Number(originYaw).EndObject();
            w.Name("data").BeginArray();
            foreach (sbyte c in cells)
            {
                if (c < -1 || c > 100) throw new ArgumentException("a cell is -1 (unknown) or 0..100", "cells");
                w.Number(c);
            }
            return new FrameData(StreamKind.Occupancy, w.EndArray().EndObject().ToString());
        }

        public static FrameData Goal(double x, double y)
        {
            var w = new JsonWriter(48).BeginObject();
            w.Name("x").Number(x).Name("y").Number(y);
            return new FrameData(StreamKind.Goal, w.EndObject().ToString());
        }
    }

    /// <summary>Encoders for the messages a world client sends. Each returns one JSON text.</summary>
    public static class ClientMessages
    {
        public static string Hello(string role, string token, string clientName)
        {
            if (role != "world" && role != "phone" && role != "console")
                throw new ArgumentException("role is world, phone or console", "role");
            if (token == null) throw new ArgumentNullException("token");
            var w = new JsonWriter().BeginObject();
            w.Name("type").String("hello").Name("version").Number(WireProtocol.Version)
                .Name("role").String(role).Name("token").String(token).Name("client").String(clientName ?? "");
            return w.EndObject().ToString();
        }

        public static string Announce(IList<StreamInfo> streams)
        {
            if (streams == null || streams.Count == 0) throw new ArgumentException("announce at least one stream", "streams");
            var w = new JsonWriter().BeginObject().Name("type").String("announce").Name("streams").BeginArray();
            foreach (StreamInfo s in streams)
            {
                w.BeginObject().Name("name").String(s.Name).Name("kind").String(StreamKinds.WireName(s.Kind));
                w.Name("rate_hz");
                if (s.RateHz.HasValue) w.Number(s.RateHz.Value); else w.Null();
                w.EndObject();
            }
            return w.EndArray().EndObject().ToString();
        }

        /// <summary>One encoded frame, for a `frames` batch (see Frames).</summary>
        public static string Frame(string stream, long seq, long t, FrameData data)
        {
            if (seq < 0) throw new ArgumentOutOfRangeException("seq");
            if (data.Json == null) throw new ArgumentException("empty frame data", "data");
            var w = new JsonWriter(48 + data.Json.Length).BeginObject();
            w.Name("stream").String(stream).Name("seq").Number(seq).Name("t").Number(t).Name("data").Raw(data.Json);
            return w.EndObject().ToString();
        }

        /// <summary>A `frames` message from frames encoded with Frame.</summary>
        public static string Frames(IList<string> encodedFrames)
        {
            if (encodedFrames == null || encodedFrames.Count == 0 || encodedFrames.Count > WireProtocol.MaxFramesPerMessage)
                throw new ArgumentException("a frames message holds 1 to " + WireProtocol.MaxFramesPerMessage + " frames");
            var w = new JsonWriter(64 + 200 * encodedFrames.Count).BeginObject().Name("type").String("frames")
                .Name("frames").BeginArray();
            foreach (string f in encodedFrames) w.Raw(f);
            return w.EndArray().EndObject().ToString();
        }

        public static string GoalReached(int taskIndex, long t)
        {
            var w = new JsonWriter().BeginObject();
            w.Name("type").String("goal_reached").Name("task_index").Number(taskIndex).Name("t").Number(t);
            return w.EndObject().ToString();
        }

        public static string Answer(string promptId, IEnumerable<KeyValuePair<string, int>> ratings, long tappedAt)
        {
            if (promptId == null) throw new ArgumentNullException("promptId");
            if (ratings == null) throw new ArgumentNullException("ratings");
            var w = new JsonWriter().BeginObject();
            w.Name("type").String("answer").Name("prompt_id").String(promptId).Name("ratings").BeginObject();
            var seen = new HashSet<string>(StringComparer.Ordinal);
            foreach (KeyValuePair<string, int> r in ratings)
            {
                if (!seen.Add(r.Key)) throw new ArgumentException("question '" + r.Key + "' rated twice", "ratings");
                w.Name(r.Key).Number(r.Value);
            }
            w.EndObject().Name("tapped_at").Number(tappedAt);
            return w.EndObject().ToString();
        }

        public static string Ping(long id, long t0)
        {
            var w = new JsonWriter(64).BeginObject();
            w.Name("type").String("ping").Name("id").Number(id).Name("t0").Number(t0);
            return w.EndObject().ToString();
        }

        /// <summary>server_time = client_time + offset + drift_ppm * 1e-6 * (client_time - at).</summary>
        public static string Clock(long offset, long rtt, double driftPpm, long at)
        {
            if (rtt < 0) throw new ArgumentOutOfRangeException("rtt");
            double drift = Math.Max(-WireProtocol.MaxDriftPpm, Math.Min(WireProtocol.MaxDriftPpm, driftPpm));
            var w = new JsonWriter(96).BeginObject();
            w.Name("type").String("clock").Name("offset").Number(offset).Name("rtt").Number(rtt)
                .Name("drift_ppm").Number(drift).Name("at").Number(at);
            return w.EndObject().ToString();
        }
    }
}
