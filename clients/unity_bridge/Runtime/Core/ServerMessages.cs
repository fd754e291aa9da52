// Server-to-client messages of the wire protocol, version 1: one class per `type`, parsed from
// JSON text by ServerMessage.Parse. Required fields must be present with the schema's types;
// optional ones take the schema's defaults. Members the schema does not list are ignored, so a
// newer server that adds a field does not break a lab's build.
using System;
using System.Collections.Generic;
using SeanTogether.Json;

namespace SeanTogether.Protocol
{
    public sealed class ProtocolException : Exception
    {
        public ProtocolException(string message) : base(message) { }
        public ProtocolException(string message, Exception inner) : base(message, inner) { }
    }

    public sealed class Question
    {
        public string Id;
        public string Text;
        /// <summary>Labels of ratings 1 to 5, in order.</summary>
        public List<string> Anchors;
    }

    /// <summary>A prompt as the participant sees it (never which behaviours switched).</summary>
    public sealed class PromptInfo
    {
        public string Id;
        public int TaskIndex;
        public string Phase; // "before" or "after" the behaviour switch
        public List<Question> Questions;
        public long OpenedAt;
    }

    public sealed class SessionState
    {
        public string SessionId;
        public string Mode;  // "vr" or "real"
        public string Phase; // idle, running, prompting, paused, between_tasks, ended
        public int TaskIndex;
        public int TaskCount;
        public string TaskName;
        public string Behaviour;
        public long Active;
        public long At;
        public PromptInfo Prompt;
        public int PromptsAnswered;
        public string EndedReason;

        /// <summary>The simulation must stand still: a protocol prompt or an experimenter pause.</summary>
        public bool IsPaused { get { return Phase == "prompting" || Phase == "paused"; } }
    }

    public abstract class ServerMessage
    {
        public abstract string Type { get; }

        /// <summary>Parse one message; throws ProtocolException for text that is not a valid
        /// server message (JSON errors included).</summary>
        public static ServerMessage Parse(string text)
        {
            JsonValue root;
            try { root = JsonParser.Parse(text); }
            catch (JsonException e) { throw new ProtocolException("not JSON: " + e.Message, e); }
            if (root.Kind != JsonKind.Object) throw new ProtocolException("a message is a JSON object");
            var o = new Fields(root.AsObject(), "");
            string type = o.Str("type");
            try
            {
                switch (type)
                {
                    case "welcome": return Welcome.From(o);
                    case "state": return new StateMessage { State = ParseState(o.Obj("state")) };
                    case "task_started": return TaskStarted.From(o);
                    case "behaviour":
                        return new BehaviourMessage
                        {
                            TaskIndex = o.Int("task_index"), Behaviour = o.Str("behaviour"),
                            Previous = o.NullableStr("previous", required: true), T = o.Long("t"),
                        };
                    case "pause":
                        return new PauseMessage
                        {
                            Reason = o.OneOf("reason", "prompt", "experimenter"),
                            Prompt = o.Has("prompt") && !o.IsNull("prompt") ? ParsePrompt(o.Obj("prompt")) : null,
                            Due = o.Long("due"),
                        };
                    case "prompt": return new PromptOpenMessage { Prompt = ParsePrompt(o.Obj("prompt")) };
                    case "prompt_closed":
                        return new PromptClosedMessage
                        {
                            PromptId = o.Str("prompt_id"),
                            Outcome = o.OneOf("outcome", "answered", "skipped", "timed_out", "missed"),
                        };
                    case "resume": return new ResumeMessage { Due = o.NullableLong("due") };
                    case "task_ended": return new TaskEndedMessage { TaskIndex = o.Int("task_index"), Reason = o.Str("reason") };
                    case "session_ended": return new SessionEndedMessage { Reason = o.Str("reason") };
                    case "answer_ack": return new AnswerAckMessage { PromptId = o.Str("prompt_id"), Duplicate = o.Bool("duplicate") };
                    case "pong":
                        return new PongMessage { Id = o.Long("id"), T0 = o.Long("t0"), T1 = o.Long("t1"), T2 = o.Long("t2") };
                    case "error":
                        return new ErrorMessage { Code = o.Str("code"), Message = o.Str("message"), Ref = o.NullableStr("ref") };
                    case "log":
                        return new LogMessage { At = o.Long("at"), Kind = o.Str("kind"), Data = o.Obj("data").Raw };
                    case "world":
                        return new WorldSnapshotMessage { At = o.Long("at"), Streams = o.Obj("streams").Raw };
                    default:
                        throw new ProtocolException("unknown message type '" + type + "'");
                }
            }
            catch (JsonException e) { throw new ProtocolException(type + ": " + e.Message, e); }
        }

        internal static SessionState ParseState(Fields o)
        {
            return new SessionState
            {
                SessionId = o.Str("session_id"),
                Mode = o.OneOf("mode", "vr", "real"),
                Phase = o.Str("phase"),
                TaskIndex = o.Int("task_index"),
                TaskCount = o.Int("task_count"),
                TaskName = o.NullableStr("task_name"),
                Behaviour = o.NullableStr("behaviour"),
                Active = o.Long("active"),
                At = o.Long("at"),
                Prompt = o.Has("prompt") && !o.IsNull("prompt") ? ParsePrompt(o.Obj("prompt")) : null,
                PromptsAnswered = o.Has("prompts_answered") ? o.Int("prompts_answered") : 0,
                EndedReason = o.NullableStr("ended_reason"),
            };
        }

        internal static PromptInfo ParsePrompt(Fields o)
        {
            var questions = new List<Question>();
            IList<JsonValue> items = o.Arr("questions");
            for (int k = 0; k < items.Count; k++)
            {
                if (items[k].Kind != JsonKind.Object) throw new ProtocolException(o.Path("questions") + "[" + k + "] is not an object");
                var q = new Fields(items[k].AsObject(), o.Path("questions") + "[" + k + "]");
                var anchors = new List<string>();
                foreach (JsonValue a in q.Arr("anchors"))
                {
                    if (a.Kind != JsonKind.String) throw new ProtocolException(q.Path("anchors") + " holds a non-string");
                    anchors.Add(a.AsString());
                }
                questions.Add(new Question { Id = q.Str("id"), Text = q.Str("text"), Anchors = anchors });
            }
            return new PromptInfo
            {
                Id = o.Str("id"), TaskIndex = o.Int("task_index"),
                Phase = o.OneOf("phase", "before", "after"), Questions = questions, OpenedAt = o.Long("opened_at"),
            };
        }

        internal static MapPose ParsePose(Fields o)
        {
            return new MapPose(o.Num("x"), o.Num("y"), o.Has("yaw") ? o.Num("yaw") : 0.0);
        }
    }

    public sealed class Welcome : ServerMessage
    {
        public override string Type { get { return "welcome"; } }
        public int Version;
        public string Role;
        public string SessionId;
        public string ParticipantId;
        /// <summary>The participant's code as the experimenter typed it (e.g. P07), or null.</summary>
        public string ParticipantCode;
        public double TimeScale;
        public long ServerTime;
        public SessionState State;

        internal static Welcome From(Fields o)
        {
            return new Welcome
            {
                Version = o.Has("version") ? o.Int("version") : 1,
                Role = o.OneOf("role", "world", "phone", "console"),
                SessionId = o.Str("session_id"),
                ParticipantId = o.NullableStr("participant_id"),
                ParticipantCode = o.NullableStr("participant_code"),
                TimeScale = o.Num("time_scale"),
                ServerTime = o.Long("server_time"),
                State = ParseState(o.Obj("state")),
            };
        }
    }

    public sealed class StateMessage : ServerMessage
    {
        public override string Type { get { return "state"; } }
        public SessionState State;
    }

    public sealed class TaskStarted : ServerMessage
    {
        public override string Type { get { return "task_started"; } }
        public int TaskIndex;
        public string Name;
        public MapPose Start;
        public MapPose Goal;
        /// <summary>Server time at which the task started.</summary>
        public long? Due;
        /// <summary>Task active time now; set only when a world joins mid-task (a catch-up, not a
        /// new task: do not put the robot back at the start).</summary>
        public long? T;

        public bool IsCatchUp { get { return T.HasValue; } }

        internal static TaskStarted From(Fields o)
        {
            return new TaskStarted
            {
                TaskIndex = o.Int("task_index"), Name = o.Str("name"),
                Start = ParsePose(o.Obj("start")), Goal = ParsePose(o.Obj("goal")),
                Due = o.NullableLong("due"), T = o.NullableLong("t"),
            };
        }
    }

    public sealed class BehaviourMessage : ServerMessage
    {
        public override string Type { get { return "behaviour"; } }
        public int TaskIndex;
        public string Behaviour;
        public string Previous;
        /// <summary>Task active time of the switch (ns).</summary>
        public long T;
    }

    public sealed class PauseMessage : ServerMessage
    {
        public override string Type { get { return "pause"; } }
        public string Reason; // "prompt" or "experimenter"
        /// <summary>The prompt to show (VR mode); null for an experimenter pause or in real mode.</summary>
        public PromptInfo Prompt;
        public long Due;
    }

    public sealed class PromptOpenMessage : ServerMessage
    {
        public override string Type { get { return "prompt"; } }
        public PromptInfo Prompt;
    }

    public sealed class PromptClosedMessage : ServerMessage
    {
        public override string Type { get { return "prompt_closed"; } }
        public string PromptId;
        public string Outcome; // answered, skipped, timed_out, missed
    }

    public sealed class ResumeMessage : ServerMessage
    {
        public override string Type { get { return "resume"; } }
        /// <summary>Server time at which active time started again.</summary>
        public long? Due;
    }

    public sealed class TaskEndedMessage : ServerMessage
    {
        public override string Type { get { return "task_ended"; } }
        public int TaskIndex;
        public string Reason;
    }

    public sealed class SessionEndedMessage : ServerMessage
    {
        public override string Type { get { return "session_ended"; } }
        public string Reason;
    }

    public sealed class AnswerAckMessage : ServerMessage
    {
        public override string Type { get { return "answer_ack"; } }
        public string PromptId;
        public bool Duplicate;
    }

    public sealed class PongMessage : ServerMessage
    {
        public override string Type { get { return "pong"; } }
        public long Id, T0, T1, T2;
    }

    public sealed class ErrorMessage : ServerMessage
    {
        public override string Type { get { return "error"; } }
        public string Code;
        public string Message;
        /// <summary>The `type` of the offending message, if known.</summary>
        public string Ref;
    }

    public sealed class LogMessage : ServerMessage
    {
        public override string Type { get { return "log"; } }
        public long At;
        public string Kind;
        public JsonObject Data;
    }

    public sealed class WorldSnapshotMessage : ServerMessage
    {
        public override string Type { get { return "world"; } }
        public long At;
        public JsonObject Streams;
    }

    /// <summary>Typed access to an object's members with errors that name the field.</summary>
    internal sealed class Fields
    {
        public readonly JsonObject Raw;
        private readonly string _path;

        public Fields(JsonObject raw, string path) { Raw = raw; _path = path; }

        public string Path(string name) { return _path.Length == 0 ? name : _path + "." + name; }

        public bool Has(string name) { return Raw.ContainsKey(name); }
        public bool IsNull(string name) { JsonValue v = Raw[name]; return v != null && v.IsNull; }

        private JsonValue Need(string name, JsonKind kind, string what)
        {
            JsonValue v = Raw[name];
            if (v == null) throw new ProtocolException(Path(name) + ": field required");
            if (v.Kind != kind) throw new ProtocolException(Path(name) + ": expected " + what + ", got " + JsonValue.KindName(v.Kind));
            return v;
        }

        public string Str(string name) { return Need(name, JsonKind.String, "a string").AsString(); }
        public bool Bool(string name) { return Need(name, JsonKind.Bool, "a boolean").AsBool(); }
        public long Long(string name) { return Need(name, JsonKind.Integer, "an integer").AsLong(); }

        public int Int(string name)
        {
            long v = Long(name);
            if (v < int.MinValue || v > int.MaxValue) throw new ProtocolException(Path(name) + ": out of range");
            return (int)v;
        }

        public double Num(string name)
        {
            JsonValue v = Raw[name];
            if (v == null) throw new ProtocolException(Path(name) + ": field required");
            if (!v.IsNumber) throw new ProtocolException(Path(name) + ": expected a number, got " + JsonValue.KindName(v.Kind));
            return v.AsDouble();
        }

        public Fields Obj(string name)
        {
            return new Fields(Need(name, JsonKind.Object, "an object").AsObject(), Path(name));
        }

        public IList<JsonValue> Arr(string name) { return Need(name, JsonKind.Array, "an array").AsArray(); }

        /// <summary>A string or null; absent means null unless the schema requires the field.</summary>
        public string NullableStr(string name, bool required = false)
        {
            JsonValue v = Raw[name];
            if (v == null)
            {
                if (required) throw new ProtocolException(Path(name) + ": field required");
                return null;
            }
            if (v.IsNull) return null;
            if (v.Kind != JsonKind.String) throw new ProtocolException(Path(name) + ": expected a string or null");
            return v.AsString();
        }

        public long? NullableLong(string name)
        {
            JsonValue v = Raw[name];
            if (v == null || v.IsNull) return null;
            if (v.Kind != JsonKind.Integer) throw new ProtocolException(Path(name) + ": expected an integer or null");
            return v.AsLong();
        }

        public string OneOf(string name, params string[] allowed)
        {
            string v = Str(name);
            if (Array.IndexOf(allowed, v) < 0)
                throw new ProtocolException(Path(name) + ": '" + v + "' is not one of " + string.Join(", ", allowed));
            return v;
        }
    }
}
