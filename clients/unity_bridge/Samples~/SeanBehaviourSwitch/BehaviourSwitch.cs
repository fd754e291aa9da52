// Sample: route the session's behaviour switches to a robot controller, one UnityEvent per
// behaviour of the study (the default study's are nav_stack, spinning and wrong_way). Wire each
// event to the method of your SEAN robot controller that starts that behaviour.
using System;
using System.Collections.Generic;
using SeanTogether.Protocol;
using SeanTogether.Unity;
using UnityEngine;
using UnityEngine.Events;

namespace SeanTogether.Samples
{
    [Serializable]
    public class BehaviourBinding
    {
        public string behaviour = "nav_stack";
        public UnityEvent onSwitch = new UnityEvent();
    }

    [AddComponentMenu("sean-together/Samples/Behaviour Switch")]
    public sealed class BehaviourSwitch : MonoBehaviour
    {
        [SerializeField] private SeanTogetherSession session;
        [SerializeField] private List<BehaviourBinding> bindings = new List<BehaviourBinding>
        {
            new BehaviourBinding { behaviour = "nav_stack" },
            new BehaviourBinding { behaviour = "spinning" },
            new BehaviourBinding { behaviour = "wrong_way" },
        };

        private void OnEnable()
        {
            if (session != null) session.BehaviourChanged += OnBehaviour;
        }

        private void OnDisable()
        {
            if (session != null) session.BehaviourChanged -= OnBehaviour;
        }

        // Runs on the main thread (the session drains its events in Update).
        private void OnBehaviour(BehaviourMessage m)
        {
            foreach (BehaviourBinding b in bindings)
            {
                if (b.behaviour != m.Behaviour) continue;
                b.onSwitch.Invoke();
                return;
            }
            Debug.LogWarning("sean-together sample: no binding for behaviour '" + m.Behaviour + "'");
        }
    }
}
