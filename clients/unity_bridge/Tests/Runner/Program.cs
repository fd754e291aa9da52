// The Mono test program for the Unity bridge's core (tests/test_unity_bridge.py builds and runs it):
//   SeanTogether.Tests.exe --unit                              the unit tests
//   SeanTogether.Tests.exe --contract DIR                      decode/encode the contract samples in DIR
//   SeanTogether.Tests.exe --live WS_URL TOKEN SESSION_ID DIR  the live session (LiveScenario.cs)
//   SeanTogether.Tests.exe --quiet WS_URL SECONDS TOKEN TOKEN  two quiet worlds (QuietWorld.cs)
// The last line is "N passed, M failed"; the exit code is 0 only when nothing failed.
using System;
using System.Globalization;
using System.Reflection;

namespace SeanTogether.Tests
{
    public static class Program
    {
        public static int Main(string[] args)
        {
            if (args.Length == 2 && args[0] == "--contract") return Contract.Run(args[1]);
            bool live = args.Length == 5 && args[0] == "--live";
            bool quiet = args.Length == 5 && args[0] == "--quiet";
            if (!live && !quiet && !(args.Length == 1 && args[0] == "--unit"))
            {
                Console.Error.WriteLine(
                    "usage: --unit | --contract DIR | --live WS_URL TOKEN SESSION_ID DIR | --quiet WS_URL SECONDS TOKEN TOKEN");
                return 2;
            }
            var results = new TestResults();
            if (live)
            {
                try { new LiveScenario(args[1], args[2], args[3], args[4], results).Run(); }
                catch (Exception e) { results.Record("Live.scenario", e); }
            }
            else if (quiet)
            {
                try { QuietWorld.Run(args[1], double.Parse(args[2], CultureInfo.InvariantCulture), args[3], args[4], results); }
                catch (Exception e) { results.Record("Quiet.scenario", e); }
            }
            else results.RunFixtures(Assembly.GetExecutingAssembly());
            foreach (string failure in results.Failures) Console.WriteLine("FAILED " + failure);
            Console.WriteLine(results.Summary);
            return results.Failed == 0 && results.Passed > 0 ? 0 : 1;
        }
    }
}
