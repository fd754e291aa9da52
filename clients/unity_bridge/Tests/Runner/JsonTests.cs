using System;
using System.Collections.Generic;
using System.Globalization;
using SeanTogether.Json;

namespace SeanTogether.Tests
{
    [TestFixture]
    public sealed class JsonTests
    {
        [Test]
        public void Epoch_nanoseconds_stay_exact_integers()
        {
            JsonValue v = JsonParser.Parse("{\"t\": 1765600000123456789, \"neg\": -9223372036854775808}");
            Check.Equal(1765600000123456789L, v.AsObject()["t"].AsLong(), "t");
            Check.Equal(long.MinValue, v.AsObject()["neg"].AsLong(), "long.MinValue");
            Check.Equal(JsonKind.Integer, v.AsObject()["t"].Kind, "kind");
            Check.Equal("{\"t\":1765600000123456789,\"neg\":-9223372036854775808}", v.ToJson(), "written back");
        }

        [Test]
        public void Integers_beyond_64_bits_are_refused_not_rounded()
        {
            Check.Throws<JsonException>(() => JsonParser.Parse("9223372036854775808"), "2^63");
            Check.Throws<JsonException>(() => JsonParser.Parse("-9223372036854775809"), "-2^63-1");
        }

        [Test]
        public void Numbers_follow_the_rfc_grammar()
        {
            Check.Near(-0.5, JsonParser.Parse("-0.5").AsDouble(), 0, "-0.5");
            Check.Near(1e-7, JsonParser.Parse("1E-7").AsDouble(), 1e-22, "1E-7");
            Check.Near(250, JsonParser.Parse("2.5e+2").AsDouble(), 0, "2.5e+2");
            Check.Equal(JsonKind.Number, JsonParser.Parse("1.0").Kind, "1.0 is a number, not an integer");
            Check.Near(3, JsonParser.Parse("3").AsDouble(), 0, "an integer reads as a double too");
            foreach (string bad in new[] { "01", "-", "1.", ".5", "+1", "1e", "1e+", "0x10", "NaN", "Infinity", "-Infinity", "1e400", "- 1" })
                Check.Throws<JsonException>(() => JsonParser.Parse(bad), "'" + bad + "' must be refused");
        }

        [Test]
        public void Strings_unescape_and_refuse_what_json_forbids()
        {
            Check.Equal("a\"b\\c/d\b\f\n\r\t\u00e9\U0001F600",
                JsonParser.Parse("\"a\\\"b\\\\c\\/d\\b\\f\\n\\r\\t\\u00e9\\ud83d\\ude00\"").AsString(), "escapes");
            Check.Equal("plain é", JsonParser.Parse("\"plain é\"").AsString(), "raw UTF-16 passes");
            foreach (string bad in new[] { "\"a", "\"\\x\"", "\"\\u12\"", "\"\\u12g4\"", "\"tab\there\"", "\"\\ud800\"", "\"\\udc00x\"", "'single'" })
                Check.Throws<JsonException>(() => JsonParser.Parse(bad), bad + " must be refused");
        }

        [Test]
        public void Structure_errors_are_refused_with_a_position()
        {
            foreach (string bad in new[] { "", " ", "{", "[1,]", "{\"a\":1,}", "{\"a\" 1}", "{a:1}", "[1 2]", "{} {}", "[1]x", "tru", "nul", "\ufeff{}", "{\"a\":1,\"a\":2}" })
                Check.Throws<JsonException>(() => JsonParser.Parse(bad), "'" + bad + "' must be refused");
            JsonException e = Check.Throws<JsonException>(() => JsonParser.Parse("[1, 2, ?]"), "position");
            Check.Equal(7, e.Position, "the error points at the bad character");
        }

        [Test]
        public void Nesting_is_limited()
        {
            string deep = new string('[', 65) + new string(']', 65);
            Check.Throws<JsonException>(() => JsonParser.Parse(deep), "65 levels");
            string ok = new string('[', 64) + new string(']', 64);
            Check.Equal(JsonKind.Array, JsonParser.Parse(ok).Kind, "64 levels");
        }

        [Test]
        public void Whitespace_is_only_what_the_rfc_allows()
        {
            Check.Equal(JsonKind.Object, JsonParser.Parse(" \t\r\n{ \"a\" : [ 1 , true , null ] } \n").Kind, "spaces");
            Check.Throws<JsonException>(() => JsonParser.Parse("\u00a0{}"), "no-break space");
        }

        [Test]
        public void Object_members_keep_their_order()
        {
            JsonObject o = JsonParser.Parse("{\"z\":1,\"a\":2,\"m\":3}").AsObject();
            var keys = new List<string>();
            foreach (KeyValuePair<string, JsonValue> kv in o) keys.Add(kv.Key);
            Check.Equal("z,a,m", string.Join(",", keys), "order");
            Check.True(o["missing"] == null, "a missing member is null");
        }

        [Test]
        public void Type_mismatches_name_both_kinds()
        {
            JsonException e = Check.Throws<JsonException>(() => JsonParser.Parse("\"s\"").AsLong(), "string as long");
            Check.True(e.Message.Contains("integer") && e.Message.Contains("string"), e.Message);
            Check.Throws<JsonException>(() => JsonParser.Parse("1.5").AsLong(), "1.5 as long");
        }

        [Test]
        public void The_writer_escapes_and_round_trips()
        {
            string tricky = "quote\" backslash\\ newline\n tab\t nul\u0000 unit\u001f é \U0001F600";
            var w = new JsonWriter().BeginObject().Name(tricky).String(tricky).EndObject();
            JsonValue back = JsonParser.Parse(w.ToString());
            Check.Equal(tricky, back.AsObject()[tricky].AsString(), "round trip");
            Check.True(w.ToString().Contains("\\u0000") && w.ToString().Contains("\\u001f"), "control characters escaped");
            Check.Throws<ArgumentException>(() => new JsonWriter().String("lone \ud800"), "a lone surrogate");
        }

        [Test]
        public void Doubles_and_floats_are_written_shortest_and_exact()
        {
            var rng = new Random(7);
            for (int k = 0; k < 20000; k++)
            {
                double d = (rng.NextDouble() - 0.5) * Math.Pow(10, rng.Next(-12, 12));
                string s = new JsonWriter().Number(d).ToString();
                Check.Equal(d, JsonParser.Parse(s).AsDouble(), "double " + s);
                float f = (float)d;
                string fs = new JsonWriter().Number(f).ToString();
                Check.Equal(f, (float)JsonParser.Parse(fs).AsDouble(), "float " + fs);
            }
            Check.Equal("0.1", new JsonWriter().Number(0.1f).ToString(), "0.1f");
            Check.Equal("0.1", new JsonWriter().Number(0.1).ToString(), "0.1");
            Check.Equal("-2", new JsonWriter().Number(-2.0).ToString(), "-2.0");
            Check.Throws<ArgumentException>(() => new JsonWriter().Number(double.NaN), "NaN");
            Check.Throws<ArgumentException>(() => new JsonWriter().Number(float.PositiveInfinity), "infinity");
        }

        [Test]
        public void Numbers_do_not_depend_on_the_machines_culture()
        {
            CultureInfo saved = CultureInfo.CurrentCulture;
            try
            {
                CultureInfo.CurrentCulture = new CultureInfo("de-DE"); // decimal comma
                Check.Equal("[1.5,-0.25]", new JsonWriter().BeginArray().Number(1.5).Number(-0.25f).EndArray().ToString(), "written");
                Check.Near(1.5, JsonParser.Parse("1.5").AsDouble(), 0, "read");
            }
            finally { CultureInfo.CurrentCulture = saved; }
        }

        [Test]
        public void The_writer_refuses_malformed_structure()
        {
            Check.Throws<InvalidOperationException>(() => new JsonWriter().BeginObject().Number(1), "value without a name");
            Check.Throws<InvalidOperationException>(() => new JsonWriter().BeginArray().Name("a"), "name in an array");
            Check.Throws<InvalidOperationException>(() => new JsonWriter().BeginObject().EndArray(), "mismatched end");
            Check.Throws<InvalidOperationException>(() => new JsonWriter().BeginObject().Name("a").EndObject(), "name without value");
            Check.Throws<InvalidOperationException>(() => new JsonWriter().BeginObject().ToString(), "unfinished");
            Check.Throws<InvalidOperationException>(() => new JsonWriter().Number(1).Number(2), "two top-level values");
            Check.Equal("{\"a\":[],\"b\":{},\"c\":null}",
                new JsonWriter().BeginObject().Name("a").BeginArray().EndArray().Name("b").BeginObject().EndObject()
                    .Name("c").Null().EndObject().ToString(), "empty containers and commas");
        }
    }
}
