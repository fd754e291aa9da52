// Sample: the division of work between the Unity bridge and the ROS adapter (docs/robot.md) in a
// SEAN scene. SEAN's robot is driven by ROS velocity commands (move_base -> cmd_vel -> SEAN's
// VelocityController), so the behaviours (nav_stack, spinning, wrong_way) are executed on the ROS
// side by `sean-together ros-adapter`, not by anything in Unity: no UnityEvent per behaviour.
// This component checks the scene once at start and says what is missing, in the Unity Console
// (never on the headset: participants are not told the behaviours).
using SeanTogether.Protocol;
using SeanTogether.Unity;
using UnityEngine;

namespace SeanTogether.Samples
{
    [AddComponentMenu("sean-together/Samples/Robot Division Check")]
    public sealed class RobotDivisionCheck : MonoBehaviour
    {
        [SerializeField] private SeanTogetherSession session;
        [Tooltip("Log each behaviour switch to the Unity Console (the experimenter's desktop).")]
        [SerializeField] private bool logSwitches = true;

        private void Start()
        {
            if (session == null)
            {
                Debug.LogError("sean-together sample: assign the Sean Together Session");
                return;
            }
            if (!session.RobotAdapter)
                Debug.LogWarning("sean-together: Robot Adapter is off, so nothing executes the behaviours on " +
                                 "SEAN's robot. Run `sean-together ros-adapter` with the session's robot token " +
                                 "(clients/ros_adapter/README.md, SEAN section) and turn Robot Adapter on: the " +
                                 "adapter then drives the robot, streams it, the pedestrians and the map, and " +
                                 "reports goal_reached; the bridge keeps the participant, the overlay and the freeze.");
        }

        private void OnEnable()
        {
            if (session != null) session.BehaviourChanged += OnBehaviour;
        }

        private void OnDisable()
        {
            if (session != null) session.BehaviourChanged -= OnBehaviour;
        }

        private void OnBehaviour(BehaviourMessage m)
        {
            if (logSwitches)
                Debug.Log("sean-together: task " + (m.TaskIndex + 1) + ": the robot switches to " + m.Behaviour +
                          (session.RobotAdapter ? " (executed by the ROS adapter)" : " (Robot Adapter is off: nothing executes it)"));
        }
    }
}
