# Reasoner prompt chain, version 1 (the paper's four stages: caption -> room type -> gating -> ranking).
# Placeholders use Python string.Template syntax ($name / ${name}); JSON braces need no escaping.
# Editing the wording of a released version changes results: copy to reasoner_v2.yaml instead.
version: reasoner_v1

# Room types the chain classifies into, each with a short natural-language phrasing. The phrasings
# describe what the room is for (they are also what the text-only `prior` backend embeds); they are
# deliberately not lists of objects.
room_types:
  kitchen: "a kitchen, where food is cooked and stored"
  bedroom: "a bedroom, where people sleep and dress"
  bathroom: "a bathroom, where people wash, bathe and use the toilet"
  living room: "a living room, where people sit, relax and watch television"
  dining room: "a dining room, where meals are eaten together"
  office: "an office or study, where people work and read"
  hallway: "a hallway, a corridor or entrance connecting the rooms"
  laundry room: "a laundry room, where clothes are washed and dried"
  garage: "a garage, where cars, bicycles and tools are kept"

# Stages that receive the image (when the request carries one).
image_stages: [caption, gate, all]

system: |
  You are the spatial-reasoning module of an indoor robot that searches an unknown building for a
  target object. You look at the robot's current camera view and at what it has mapped so far, and you
  answer ONLY with one JSON object that follows the requested schema exactly: no prose, no code fences.

stages:
  caption:
    prompt: |
      Step 1 -- scene caption.
      ${image_note}
      Objects the detector reported in this view: ${visible_labels}.
      Describe the scene in one short sentence: what kind of space it is and the main furniture.
    output: '{"caption": "<one sentence>"}'

  room:
    prompt: |
      Step 2 -- room type.
      Scene caption: ${caption}
      Objects reported in this view: ${visible_labels}.
      Classify the room the robot is in. Room types: ${room_list}.
      Give a probability for every room type (they must sum to 1) and the most likely one.
    output: '{"room_type": "<one of the room types>", "room_probabilities": {"<room type>": <probability>, ...}}'

  gate:
    prompt: |
      Step 3 -- perception gating.
      The target is: "${goal}".
      Scene caption: ${caption}
      Room type: ${room_type}.
      ${image_note}
      How likely is it that the target is in this room or visible in this view? Answer with a number in
      [0, 1]: 0 = certainly not here, 1 = it is in view.
    output: '{"gate": <number in [0, 1]>}'

  rank:
    prompt: |
      Step 4 -- frontier ranking.
      The target is: "${goal}".
      Current room: ${room_type}. Scene caption: ${caption}
      The robot can explore these frontiers (boundaries between mapped and unknown space); bearings are
      relative to the robot's heading, positive to the left:
      ${frontier_table}
      Recent history: ${history}
      Give, for every frontier id, the probability that exploring it leads to the target soonest. Use
      commonsense about where such objects are found, the rooms the mapped landmarks suggest, and distance.
      The probabilities must sum to 1 and cover every frontier id listed.
    output: '{"frontier_scores": {"<frontier id>": <probability>, ...}}'

  all:
    prompt: |
      The target is: "${goal}".
      ${image_note}
      Objects the detector reported in this view: ${visible_labels}.
      Frontiers the robot can explore (boundaries between mapped and unknown space); bearings are relative
      to the robot's heading, positive to the left:
      ${frontier_table}
      Recent history: ${history}
      Reason in four steps and report all four results:
      1. caption: describe the scene in one short sentence;
      2. room type: classify the room among ${room_list}, with a probability for every room type (sum 1);
      3. gate: the probability in [0, 1] that the target is in this room or in view;
      4. frontier ranking: for every frontier id, the probability (sum 1) that exploring it leads to the
         target soonest, using commonsense about where such objects are found, the rooms the mapped
         landmarks suggest, and distance.
    output: >-
      {"caption": "<one sentence>", "room_type": "<one of the room types>",
      "room_probabilities": {"<room type>": <probability>, ...}, "gate": <number in [0, 1]>,
      "frontier_scores": {"<frontier id>": <probability>, ...}}

# Appended to every stage prompt.
output_instruction: |
  Answer with exactly one JSON object of this form and nothing else:
  ${output}
  Frontier ids in this request: ${frontier_ids}.

# Used when a previous reply could not be parsed (one retry).
repair: |
  Your previous answer could not be used: ${error}
  Answer again with exactly one valid JSON object of the requested form and nothing else.

no_image_note: "No camera image is available for this step; rely on the reported objects."
image_note: "The attached image is the robot's current camera view."
