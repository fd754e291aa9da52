// A minimal test harness for Mono (no NUnit on Debian's mono-mcs): methods marked [Test] in
// classes marked [TestFixture] run in declaration order; each failed check is reported with its
// message, and the run ends with "N passed, M failed", which tests/test_unity_bridge.py reads.
using System;
using System.Collections.Generic;
using System.Reflection;

namespace SeanTogether.Tests
{
    [AttributeUsage(AttributeTargets.Class)] public sealed class TestFixtureAttribute : Attribute { }
    [AttributeUsage(AttributeTargets.Method)] public sealed class TestAttribute : Attribute { }

    public sealed class AssertionFailed : Exception
    {
        public AssertionFailed(string message) : base(message) { }
    }

    public static class Check
    {
        public static void True(bool condition, string what)
        {
            if (!condition) throw new AssertionFailed(what);
        }

        public static void Equal<T>(T expected, T actual, string what)
        {
            if (!EqualityComparer<T>.Default.Equals(expected, actual))
                throw new AssertionFailed(what + ": expected <" + expected + ">, got <" + actual + ">");
        }

        public static void Near(double expected, double actual, double tolerance, string what)
        {
            if (double.IsNaN(actual) || Math.Abs(expected - actual) > tolerance)
                throw new AssertionFailed(what + ": expected " + expected + " +- " + tolerance + ", got " + actual);
        }

        public static TException Throws<TException>(Action action, string what) where TException : Exception
        {
            try { action(); }
            catch (TException e) { return e; }
            catch (Exception e) { throw new AssertionFailed(what + ": expected " + typeof(TException).Name + ", got " + e.GetType().Name + ": " + e.Message); }
            throw new AssertionFailed(what + ": expected " + typeof(TException).Name + ", nothing was thrown");
        }
    }

    public sealed class TestResults
    {
        public int Passed, Failed;
        public readonly List<string> Failures = new List<string>();

        public void Record(string name, Exception error)
        {
            if (error == null)
            {
                Passed++;
                Console.WriteLine("PASS " + name);
                return;
            }
            Failed++;
            string message = error is AssertionFailed ? error.Message : error.ToString();
            Failures.Add(name + ": " + message);
            Console.WriteLine("FAIL " + name + ": " + message);
        }

        public void Run(string name, Action test)
        {
            Exception error = null;
            try { test(); }
            catch (TargetInvocationException e) { error = e.InnerException ?? e; }
            catch (Exception e) { error = e; }
            Record(name, error);
        }

        public void RunFixtures(Assembly assembly)
        {
            foreach (Type type in assembly.GetTypes())
            {
                if (type.GetCustomAttribute<TestFixtureAttribute>() == null) continue;
                foreach (MethodInfo method in type.GetMethods(BindingFlags.Public | BindingFlags.Static | BindingFlags.Instance))
                {
                    if (method.GetCustomAttribute<TestAttribute>() == null) continue;
                    MethodInfo m = method;
                    Run(type.Name + "." + m.Name, () =>
                    {
                        object instance = m.IsStatic ? null : Activator.CreateInstance(type);
                        m.Invoke(instance, null);
                    });
                }
            }
        }

        public string Summary { get { return Passed + " passed, " + Failed + " failed"; } }
    }
}
