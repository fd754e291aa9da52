// Sample: a status line on the desktop window (OnGUI is not drawn in the headset), so the
// experimenter sees whether the bridge is connected and whether the simulation is frozen. It
// deliberately leaves out the current behaviour: participants are not told which behaviours the
// robot switches between, and a desktop mirror is often in view.
using SeanTogether.Unity;
using UnityEngine;

namespace SeanTogether.Samples
{
    [AddComponentMenu("sean-together/Samples/Experimenter Status")]
    public sealed class ExperimenterStatus : MonoBehaviour
    {
        [SerializeField] private SeanTogetherSession session;

        private void OnGUI()
        {
            if (session == null) return;
            string text = "sean-together: " + session.Status +
                          (session.TaskIndex >= 0 ? " | task " + (session.TaskIndex + 1) : "") +
                          (session.IsFrozen ? " | PAUSED" : "") +
                          (session.RobotAdapter ? " | robot: ROS adapter" : "");
            GUI.Label(new Rect(10, 10, 900, 24), text);
        }
    }
}
