using System;
using System.Collections.Generic;
using SeanTogether.Json;
using SeanTogether.Protocol;

namespace SeanTogether.Tests
{
    [TestFixture]
    public sealed class ClientMessageTests
    {
        [Test]
        public void Hello_names_the_world_role_and_protocol_version()
        {
            JsonObject o = JsonParser.Parse(ClientMessages.Hello("world", "tok\"en", "unity-bridge/0.1")).AsObject();
            Check.Equal("hello", o["type"].AsString(), "type");
            Check.Equal(1L, o["version"].AsLong(), "version");
            Check.Equal("world", o["role"].AsString(), "role");
            Check.Equal("tok\"en", o["token"].AsString(), "token");
            Check.Throws<ArgumentException>(() => ClientMessages.Hello("robot", "t", ""), "unknown role");
        }

        [Test]
        public void Stream_names_follow_the_schema_pattern()
        {
            new StreamInfo("robot_pose", StreamKind.RobotPose, 60);
            new StreamInfo("a" + new string('b', 47), StreamKind.Gaze);
            foreach (string bad in new[] { "", "Robot", "1robot", "robot-pose", "a" + new string('b', 48), "robot pose" })
                Check.Throws<ArgumentException>(() => new StreamInfo(bad, StreamKind.Gaze), "'" + bad + "'");
            Check.Throws<ArgumentException>(() => new StreamInfo("gaze", StreamKind.Gaze, 0), "rate 0");
        }

        [Test]
        public void Announce_lists_every_standard_stream_with_its_kind()
        {
            JsonObject o = JsonParser.Parse(ClientMessages.Announce(StreamInfo.Standard())).AsObject();
            var kinds = new List<string>();
            foreach (JsonValue s in o["streams"].AsArray()) kinds.Add(s.AsObject()["kind"].AsString());
            Check.Equal("robot_pose,participant_pose,pedestrians,gaze,face,occupancy,goal", string.Join(",", kinds), "kinds");
            Check.True(o["streams"].AsArray()[5].AsObject()["rate_hz"].IsNull, "occupancy has no nominal rate");
        }

        [Test]
        public void With_a_robot_adapter_the_bridge_announces_the_participant_only()
        {
            JsonObject o = JsonParser.Parse(ClientMessages.Announce(StreamInfo.ParticipantOnly())).AsObject();
            var names = new List<string>();
            foreach (JsonValue s in o["streams"].AsArray()) names.Add(s.AsObject()["name"].AsString());
            Check.Equal("participant_pose,gaze,face", string.Join(",", names), "names");
        }

        [Test]
        public void Answers_keep_question_order_and_refuse_a_question_twice()
        {
            var ratings = new List<KeyValuePair<string, int>>
            {
                new KeyValuePair<string, int>("competence", 4), new KeyValuePair<string, int>("surprise", 2),
                new KeyValuePair<string, int>("intention", 5),
            };
            string text = ClientMessages.Answer("p0003", ratings, 1765600012000000000L);
            Check.Equal("{\"type\":\"answer\",\"prompt_id\":\"p0003\",\"ratings\":{\"competence\":4,\"surprise\":2,\"intention\":5},\"tapped_at\":1765600012000000000}", text, "answer");
            ratings.Add(new KeyValuePair<string, int>("surprise", 1));
            Check.Throws<ArgumentException>(() => ClientMessages.Answer("p0003", ratings, 0), "duplicate question");
        }

        [Test]
        public void Clock_reports_clamp_drift_to_the_schema_range()
        {
            JsonObject o = JsonParser.Parse(ClientMessages.Clock(-3217000000L, 250000, 4321.5, 1765600000000000000L)).AsObject();
            Check.Equal(-3217000000L, o["offset"].AsLong(), "offset");
            Check.Near(1000, o["drift_ppm"].AsDouble(), 0, "drift clamped");
            Check.Throws<ArgumentOutOfRangeException>(() => ClientMessages.Clock(0, -1, 0, 0), "negative rtt");
        }

        [Test]
        public void Frame_data_is_checked_against_its_kind()
        {
            Check.Throws<ArgumentException>(() => FrameData.Face(new float[72], true, true), "72 face values");
            Check.Throws<ArgumentException>(() => FrameData.Occupancy(0.1, 2, 2, 0, 0, 0, new sbyte[3]), "3 cells for 2x2");
            Check.Throws<ArgumentException>(() => FrameData.Occupancy(0.1, 1, 1, 0, 0, 0, new sbyte[] { 101 }), "cell 101");
            Check.Throws<ArgumentException>(() => FrameData.RobotPose(double.NaN, 0, 0), "NaN pose");
            JsonObject p = JsonParser.Parse(FrameData.ParticipantPose(1, 2, 0.5, null).Json).AsObject();
            Check.True(p["head_yaw"].IsNull, "no head yaw");
            JsonObject ped = JsonParser.Parse(FrameData.Pedestrians(new[] { new PedestrianPose("agent#1", 1, 2, 3) }).Json).AsObject();
            Check.Equal("agent#1", ped["agents"].AsArray()[0].AsObject()["id"].AsString(), "agent id");
        }
    }

    [TestFixture]
    public sealed class ServerMessageTests
    {
        private const string State =
            "{\"session_id\":\"s1\",\"mode\":\"vr\",\"phase\":\"prompting\",\"task_index\":0,\"task_count\":4," +
            "\"task_name\":\"task-1\",\"behaviour\":\"nav_stack\",\"active\":3500000000,\"at\":1765600000123456789," +
            "\"prompt\":{\"id\":\"p0001\",\"task_index\":0,\"phase\":\"before\",\"opened_at\":1765600000123456000," +
            "\"questions\":[{\"id\":\"competence\",\"text\":\"How competent?\",\"anchors\":[\"1\",\"2\",\"3\",\"4\",\"5\"]}]}," +
            "\"prompts_answered\":0,\"ended_reason\":null}";

        [Test]
        public void A_welcome_carries_the_state_and_its_open_prompt()
        {
            var w = (Welcome)ServerMessage.Parse("{\"type\":\"welcome\",\"version\":1,\"role\":\"world\",\"session_id\":\"s1\"," +
                "\"participant_id\":null,\"time_scale\":1.0,\"server_time\":1765600000123456789,\"state\":" + State + "}");
            Check.Equal("s1", w.SessionId, "session");
            Check.Equal(1765600000123456789L, w.ServerTime, "server time exact");
            Check.True(w.State.IsPaused, "prompting is paused");
            Check.Equal("p0001", w.State.Prompt.Id, "open prompt");
            Check.Equal("competence", w.State.Prompt.Questions[0].Id, "question");
            Check.Equal(5, w.State.Prompt.Questions[0].Anchors.Count, "anchors");
        }

        [Test]
        public void Optional_fields_take_the_schema_defaults()
        {
            var t = (TaskStarted)ServerMessage.Parse("{\"type\":\"task_started\",\"task_index\":1,\"name\":\"task-2\"," +
                "\"start\":{\"x\":26,\"y\":16,\"yaw\":3.14159},\"goal\":{\"x\":4,\"y\":17}}");
            Check.True(!t.IsCatchUp && t.Due == null, "no t, no due");
            Check.Near(0, t.Goal.Yaw, 0, "goal yaw defaults to 0");
            var catchUp = (TaskStarted)ServerMessage.Parse("{\"type\":\"task_started\",\"task_index\":1,\"name\":\"task-2\"," +
                "\"start\":{\"x\":26,\"y\":16},\"goal\":{\"x\":4,\"y\":17},\"due\":null,\"t\":1500000000}");
            Check.True(catchUp.IsCatchUp, "t means a catch-up");
            var resume = (ResumeMessage)ServerMessage.Parse("{\"type\":\"resume\"}");
            Check.True(resume.Due == null, "resume without due");
            var pause = (PauseMessage)ServerMessage.Parse("{\"type\":\"pause\",\"reason\":\"experimenter\",\"due\":5}");
            Check.True(pause.Prompt == null, "an experimenter pause has no prompt");
        }

        [Test]
        public void Unknown_members_are_ignored_for_forward_compatibility()
        {
            var r = (ResumeMessage)ServerMessage.Parse("{\"type\":\"resume\",\"due\":7,\"added_in_v1_1\":{\"x\":[1]}}");
            Check.Equal(7L, r.Due.Value, "due");
        }

        [Test]
        public void Invalid_messages_name_the_field()
        {
            var cases = new Dictionary<string, string>
            {
                { "[1]", "object" },
                { "{\"no_type\":1}", "type" },
                { "{\"type\":\"teleport\"}", "teleport" },
                { "{\"type\":\"answer_ack\",\"prompt_id\":\"p1\"}", "duplicate" },
                { "{\"type\":\"pong\",\"id\":1,\"t0\":1.5,\"t1\":2,\"t2\":3}", "t0" },
                { "{\"type\":\"behaviour\",\"task_index\":0,\"behaviour\":\"x\",\"t\":0}", "previous" },
                { "{\"type\":\"prompt_closed\",\"prompt_id\":\"p1\",\"outcome\":\"lost\"}", "outcome" },
                { "{\"type\":\"state\",\"state\":{\"session_id\":\"s\",\"mode\":\"ar\",\"phase\":\"idle\",\"task_index\":0,\"task_count\":1,\"active\":0,\"at\":0}}", "state.mode" },
                { "{\"type\":\"pause\",\"reason\":\"prompt\",\"due\":1,\"prompt\":{\"id\":\"p\",\"task_index\":0,\"phase\":\"before\",\"opened_at\":1,\"questions\":[{\"id\":\"q\",\"text\":\"t\",\"anchors\":[1]}]}}", "anchors" },
                { "not json", "not JSON" },
            };
            foreach (KeyValuePair<string, string> c in cases)
            {
                ProtocolException e = Check.Throws<ProtocolException>(() => ServerMessage.Parse(c.Key), c.Key);
                Check.True(e.Message.Contains(c.Value), "'" + e.Message + "' should mention " + c.Value);
            }
        }
    }

    [TestFixture]
    public sealed class FacialFeatureTests
    {
        [Test]
        public void The_73_names_are_in_protocol_order()
        {
            Check.Equal(73, FacialFeatures.Names.Length, "count");
            Check.Equal(0, FacialFeatures.IndexOf("gaze_origin_mm_left_x"), "first eye feature");
            Check.Equal(35, FacialFeatures.IndexOf("eye_frown_right"), "last eye feature");
            Check.Equal(36, FacialFeatures.IndexOf("jaw_right"), "LipShape_v2 0");
            Check.Equal(36 + 26, FacialFeatures.IndexOf("tongue_longstep1"), "LipShape_v2 26");
            Check.Equal(72, FacialFeatures.IndexOf("tongue_downleft_morph"), "LipShape_v2 36");
            Check.Equal(73, new HashSet<string>(FacialFeatures.Names).Count, "unique");
        }

        private static EyeSample Eye(float seed)
        {
            return new EyeSample
            {
                GazeOriginX = seed + 0.1f, GazeOriginY = seed + 0.2f, GazeOriginZ = seed + 0.3f,
                GazeDirectionX = seed + 0.4f, GazeDirectionY = seed + 0.5f, GazeDirectionZ = seed + 0.6f,
                PupilDiameterMm = seed + 0.7f, Openness = seed + 0.8f, PupilPositionX = seed + 0.9f, PupilPositionY = seed + 0.95f,
                OpennessValid = true, GazeDirectionValid = true,
            };
        }

        [Test]
        public void Sdk_samples_land_on_their_named_features()
        {
            var lip = new float[60];
            for (int k = 0; k < 60; k++) lip[k] = k / 100f;
            bool eyeValid, lipValid;
            float[] v = FaceVector.Build(true, Eye(1), Eye(2), Eye(3),
                new EyeExpressionSample { Wide = 0.11f, Squeeze = 0.12f, Frown = 0.13f },
                new EyeExpressionSample { Wide = 0.21f, Squeeze = 0.22f, Frown = 0.23f },
                true, lip, 37, out eyeValid, out lipValid);
            Func<string, float> f = name => v[FacialFeatures.IndexOf(name)];
            Check.Equal(1.1f, f("gaze_origin_mm_left_x"), "left origin x");
            Check.Equal(2.3f, f("gaze_origin_mm_right_z"), "right origin z");
            Check.Equal(1.5f, f("gaze_direction_normalized_left_y"), "left direction y");
            Check.Equal(2.6f, f("gaze_direction_normalized_right_z"), "right direction z");
            Check.Equal(2.7f, f("pupil_diameter_mm_right"), "right pupil");
            Check.Equal(1.8f, f("eye_openness_left"), "left openness");
            Check.Equal(2.95f, f("pupil_position_in_sensor_area_right_y"), "right pupil position y");
            Check.Equal(3.4f, f("gaze_direction_normalized_combined_x"), "combined direction x");
            Check.Equal(3.8f, f("eye_openness_combined"), "combined openness");
            Check.Equal(3.9f, f("pupil_position_in_sensor_area_combined_x"), "combined pupil position x");
            Check.Equal(0.21f, f("eye_wide_right"), "right wide");
            Check.Equal(0.12f, f("eye_squeeze_left"), "left squeeze");
            Check.Equal(0.23f, f("eye_frown_right"), "right frown");
            Check.Equal(0.00f, f("jaw_right"), "Jaw_Right = 0");
            Check.Equal(0.03f, f("jaw_open"), "Jaw_Open = 3");
            Check.Equal(0.31f, f("tongue_roll"), "Tongue_Roll = 31");
            Check.Equal(0.36f, f("tongue_downleft_morph"), "Tongue_DownLeft_Morph = 36");
            Check.True(eyeValid && lipValid, "valid");
        }

        [Test]
        public void Missing_or_broken_samples_are_marked_invalid()
        {
            bool eyeValid, lipValid;
            var noExpr = new EyeExpressionSample();
            EyeSample blinkLeft = Eye(1);
            blinkLeft.OpennessValid = false;
            FaceVector.Build(true, blinkLeft, Eye(2), Eye(3), noExpr, noExpr, false, null, 37, out eyeValid, out lipValid);
            Check.True(!eyeValid && !lipValid, "left openness invalid; no lip sample");
            EyeSample nan = Eye(1);
            nan.PupilDiameterMm = float.NaN;
            var lip = new float[60];
            lip[4] = float.PositiveInfinity;
            float[] v = FaceVector.Build(true, nan, Eye(2), Eye(3), noExpr, noExpr, true, lip, 37, out eyeValid, out lipValid);
            Check.True(!eyeValid && !lipValid, "non-finite values invalidate their group");
            Check.Equal(0f, v[FacialFeatures.IndexOf("pupil_diameter_mm_left")], "NaN becomes 0");
            Check.Equal(0f, v[FacialFeatures.IndexOf("mouth_ape_shape")], "infinity becomes 0");
            FrameData.Face(v, eyeValid, lipValid); // encodable
        }

        [Test]
        public void An_older_sdk_with_33_lip_shapes_leaves_the_tongue_morphs_zero()
        {
            var lip = new float[60];
            for (int k = 0; k < 60; k++) lip[k] = 0.5f;
            bool eyeValid, lipValid;
            float[] v = FaceVector.Build(false, new EyeSample(), new EyeSample(), new EyeSample(), new EyeExpressionSample(),
                new EyeExpressionSample(), true, lip, 33, out eyeValid, out lipValid);
            Check.Equal(0.5f, v[FacialFeatures.IndexOf("tongue_longstep2")], "shape 32");
            Check.Equal(0f, v[FacialFeatures.IndexOf("tongue_upright_morph")], "shape 33");
            Check.True(!eyeValid && lipValid, "validity");
        }
    }

    [TestFixture]
    public sealed class LikertFormTests
    {
        private static PromptInfo Prompt()
        {
            var anchors = new List<string> { "a", "b", "c", "d", "e" };
            return new PromptInfo
            {
                Id = "p0001", Phase = "before", Questions = new List<Question>
                {
                    new Question { Id = "competence", Text = "?", Anchors = anchors },
                    new Question { Id = "surprise", Text = "?", Anchors = anchors },
                    new Question { Id = "intention", Text = "?", Anchors = anchors },
                },
            };
        }

        [Test]
        public void Submits_once_every_question_is_rated_and_only_once()
        {
            var form = new LikertForm(Prompt());
            form.Select(0, 4);
            form.Select(2, 5);
            Check.True(!form.CanSubmit && form.Submit() == null, "incomplete");
            form.Select(1, 1);
            form.Select(1, 2); // changing a choice is fine before submitting
            List<KeyValuePair<string, int>> ratings = form.Submit();
            Check.Equal("competence=4,surprise=2,intention=5",
                string.Join(",", ratings.ConvertAll(r => r.Key + "=" + r.Value)), "ratings in question order");
            Check.True(form.Submit() == null, "a second submit does nothing");
            form.Select(0, 1);
            Check.Equal(4, form.RatingOf(0), "no change after submitting");
            Check.Throws<ArgumentOutOfRangeException>(() => new LikertForm(Prompt()).Select(0, 6), "rating 6");
        }
    }
}
