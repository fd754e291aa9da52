// The cross-language contract check, driven by tests/test_unity_bridge.py: the server's own
// models (pydantic) write one example of every server message; this program parses each with the
// C# client and writes back every field it understood, so Python can compare field by field.
// The other way round, it writes one of every client message and frame kind, which Python
// validates with the server's models. Neither side is hand-written against the other.
using System;
using System.Collections;
using System.Collections.Generic;
using System.IO;
using System.Reflection;
using System.Text;
using SeanTogether.Json;
using SeanTogether.Protocol;

namespace SeanTogether.Tests
{
    public static class Contract
    {
        /// <summary>Reads `valid.jsonl` and `invalid.jsonl` from dir; writes `decoded.jsonl`,
        /// `refused.jsonl`, `client.jsonl` and `facial_features.txt` there.</summary>
        public static int Run(string dir)
        {
            var decoded = new StringBuilder();
            foreach (string line in File.ReadAllLines(Path.Combine(dir, "valid.jsonl")))
            {
                if (line.Length == 0) continue;
                var w = new JsonWriter();
                try { Dump(w, ServerMessage.Parse(line)); }
                catch (ProtocolException e) { w = new JsonWriter().BeginObject().Name("error").String(e.Message).EndObject(); }
                decoded.Append(w.ToString()).Append('\n');
            }
            File.WriteAllText(Path.Combine(dir, "decoded.jsonl"), decoded.ToString());

            var refused = new StringBuilder();
            foreach (string line in File.ReadAllLines(Path.Combine(dir, "invalid.jsonl")))
            {
                if (line.Length == 0) continue;
                var w = new JsonWriter().BeginObject();
                try { ServerMessage.Parse(line); w.Name("refused").Bool(false); }
                catch (ProtocolException e) { w.Name("refused").Bool(true).Name("error").String(e.Message); }
                refused.Append(w.EndObject().ToString()).Append('\n');
            }
            File.WriteAllText(Path.Combine(dir, "refused.jsonl"), refused.ToString());

            File.WriteAllText(Path.Combine(dir, "client.jsonl"), string.Join("\n", ClientSamples()) + "\n");
            // The 73 facial feature names in the order the face vector is built in, so Python can
            // check them against protocol/features.py name by name, not just by count.
            File.WriteAllText(Path.Combine(dir, "facial_features.txt"), string.Join("\n", FacialFeatures.Names) + "\n");
            return 0;
        }

        private static List<string> ClientSamples()
        {
            var face = new float[FacialFeatures.Count];
            for (int k = 0; k < face.Length; k++) face[k] = (float)Math.Sin(k) * 3.5f;
            face[3] = float.Epsilon;
            face[4] = -0f;
            var cells = new sbyte[6] { -1, 0, 100, 50, 0, -1 };
            const long t = 1765600000123456789L;
            var frames = new List<string>
            {
                ClientMessages.Frame("robot_pose", 0, t, FrameData.RobotPose(1.25, -2.5, Math.PI)),
                ClientMessages.Frame("participant_pose", 0, t + 1, FrameData.ParticipantPose(3, 4, -0.5, 0.25)),
                ClientMessages.Frame("participant_pose", 1, t + 2, FrameData.ParticipantPose(3, 4, -0.5, null)),
                ClientMessages.Frame("pedestrians", 0, t + 3, FrameData.Pedestrians(new PedestrianPose[0])),
                ClientMessages.Frame("pedestrians", 1, t + 4, FrameData.Pedestrians(new[]
                    { new PedestrianPose("Agent(Clone)#-1234", 1e-300, 1e300, -3.0), new PedestrianPose("ünïcødé \"q\"", 0, 0, 0) })),
                ClientMessages.Frame("gaze", 0, t + 5, FrameData.Gaze(0.3, -0.1, false)),
                ClientMessages.Frame("face", 0, t + 6, FrameData.Face(face, true, false)),
                ClientMessages.Frame("occupancy", 0, t + 7, FrameData.Occupancy(0.1, 3, 2, -1.5, 2.25, 0.5, cells)),
                ClientMessages.Frame("goal", 0, t + 8, FrameData.Goal(26, 16)),
            };
            var ratings = new List<KeyValuePair<string, int>>
            {
                new KeyValuePair<string, int>("competence", 4), new KeyValuePair<string, int>("surprise", 2),
                new KeyValuePair<string, int>("intention", 5),
            };
            return new List<string>
            {
                ClientMessages.Hello("world", "device-token.with+odd/chars=", "sean-together-unity-bridge/0.1"),
                ClientMessages.Announce(StreamInfo.Standard()),
                ClientMessages.Frames(frames),
                ClientMessages.GoalReached(2, t),
                ClientMessages.Answer("p0003", ratings, t),
                ClientMessages.Ping(17, t),
                ClientMessages.Clock(-3217000000L, 412345, -49.75, t),
            };
        }

        // Public fields, PascalCase to snake_case: TaskIndex -> task_index, T0 -> t0.
        private static void Dump(JsonWriter w, object value)
        {
            if (value == null) { w.Null(); return; }
            if (value is string) { w.String((string)value); return; }
            if (value is bool) { w.Bool((bool)value); return; }
            if (value is int) { w.Number((int)value); return; }
            if (value is long) { w.Number((long)value); return; }
            if (value is double) { w.Number((double)value); return; }
            if (value is JsonObject) { w.Value(JsonValue.FromObject((JsonObject)value)); return; }
            var list = value as IList;
            if (list != null)
            {
                w.BeginArray();
                foreach (object item in list) Dump(w, item);
                w.EndArray();
                return;
            }
            w.BeginObject();
            foreach (FieldInfo f in value.GetType().GetFields(BindingFlags.Public | BindingFlags.Instance))
            {
                w.Name(Snake(f.Name));
                Dump(w, f.GetValue(value));
            }
            w.EndObject();
        }

        private static string Snake(string name)
        {
            var sb = new StringBuilder();
            for (int k = 0; k < name.Length; k++)
            {
                char c = name[k];
                if (char.IsUpper(c) && k > 0) sb.Append('_');
                sb.Append(char.ToLowerInvariant(c));
            }
            return sb.ToString();
        }
    }
}
